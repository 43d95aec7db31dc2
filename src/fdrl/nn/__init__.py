"""Building blocks shared by the representation and RL stages."""
