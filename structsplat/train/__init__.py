"""Training loop, losses and schedules."""
