"""The overseer: the expert policy π* and the delayed takeover decision."""
