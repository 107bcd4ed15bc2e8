"""Mathematics: rotations, hybrid functions, finite-horizon LQ."""
