"""Learning her utility: the driver models, decision trees, meta-learning (MAML with torch.func), adaptation to
one driver (from trees, SPEC 7; from her drive rows, SPEC 12), her engagement (SPEC 17), many roads (SPEC 14) and
meta-learning from the recorded drives of several people (SPEC 16)."""
from .adaptation import adapt_parameters, adapt_utility
from .data import Records, StageBatch, TreeIndex, generate_dataset, generate_trees, pack_stage
from .drives import DriveData, drive_data, drives_iterate, drives_meta_iteration, drives_test_loss, split_rows
from .engagement import Engaged, answer_nll, engagement_logit, planner_sigma
from .features import FeatureModel, effective_coefficients, nearest_type, true_coefficients
from .meta import maml_grads, maml_update, meta_iteration, predictive_loss, replace_row_means, successive_dp, tree_map
from .models import ResidualModel, StructuredModel, TabularModel, driver_model, model_class, model_of, params_to
from .rows import adapt_online, drive_rows, fisher, online_loss, posterior_precision, row_continuations

__all__ = [
    "adapt_parameters", "adapt_utility", "Records", "StageBatch", "TreeIndex", "generate_dataset", "generate_trees",
    "pack_stage", "DriveData", "drive_data", "drives_iterate", "drives_meta_iteration", "drives_test_loss",
    "split_rows", "Engaged", "answer_nll", "engagement_logit", "planner_sigma", "FeatureModel",
    "effective_coefficients", "nearest_type", "true_coefficients", "maml_grads", "maml_update", "meta_iteration",
    "predictive_loss", "replace_row_means", "successive_dp", "tree_map", "ResidualModel", "StructuredModel",
    "TabularModel", "driver_model", "model_class", "model_of", "params_to", "adapt_online", "drive_rows", "fisher",
    "online_loss", "posterior_precision", "row_continuations",
]
