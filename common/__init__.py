"""Parts every service shares: the driving vocabulary, segments, models, losses, metrics, codec."""

from common.threads import prefer_passive_waiting

# Before anything imports torch: its OpenMP threads then sleep at barriers instead of
# spinning, so training does not collapse beside other work (common/threads.py).
prefer_passive_waiting()
