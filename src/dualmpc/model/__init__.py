"""The model: linear systems, the Bayesian belief over theta = vec([A B]), the information weight, the metrics."""
