"""Real images to adjusted models: RPC-guided tie-point matching and the bundle pipeline."""
