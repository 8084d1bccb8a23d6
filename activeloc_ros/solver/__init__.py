"""The offline solver: view grid, covariance set, local and global DP, the policy and its file."""
