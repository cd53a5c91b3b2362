"""Evaluation as a package API: a meta checkpoint's schemes, starts and drivers in a world, as typed records
with their summary, markdown and figures (``evaluate.py`` and the experiments call it)::

    spec = evaluation_spec(config, world, types=[2], schemes=["adapted", "oracle"], starts="all")
    result = evaluate(ck, config, world, spec, records)
    print(result.markdown()); result.summary[0]["success_rate"]
"""
from .evaluate import Evaluation, EvaluationSpec, checked_offsets, evaluate, evaluate_checkpoint, evaluation_spec
from .records import DriveRecord, by_scheme_and_drive, drive_regrets, summary, sweep_summary, with_mismatch

__all__ = ["Evaluation", "EvaluationSpec", "checked_offsets", "evaluate", "evaluate_checkpoint", "evaluation_spec",
           "DriveRecord", "by_scheme_and_drive", "drive_regrets", "summary", "sweep_summary", "with_mismatch"]
