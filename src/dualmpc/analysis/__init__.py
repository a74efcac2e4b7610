"""Analysis of results Datasets: the claims report, the exact covariance sensitivity, the information totals."""
