"""Online planners: the shared interface, the DP planner, the baselines and their registry."""
