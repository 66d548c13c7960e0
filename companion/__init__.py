"""Formation companion: the per-vehicle flight software of the leader-follower swarm."""
