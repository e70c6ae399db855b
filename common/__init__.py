"""Parts every service shares: the driving vocabulary, segments, models, losses, metrics, codec."""
