"""Learning her utility: the driver models, decision trees, meta-learning (MAML with torch.func) and adaptation to one driver."""
