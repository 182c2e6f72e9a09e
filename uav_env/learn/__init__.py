"""Learning helpers: SB3 feature extractors (``features``, needs torch) and trained policies
as batch policies (``policies``, needs stable-baselines3 for loading)."""
