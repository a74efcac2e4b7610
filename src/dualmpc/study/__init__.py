"""Studies: the applied methods, noise streams, configuration, Algorithm 1, the post-learning evaluation, runs."""
