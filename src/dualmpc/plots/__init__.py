"""Figures drawn from results Datasets (no computation): the paper's figures, the information figure, the alpha sweep."""
