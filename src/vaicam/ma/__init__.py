"""The model approximator: state layouts, the ensemble, training, checkpoints, predictors."""
