"""Layouts of the DistributionShift family: W wall, . floor, L lava, G goal, start > v < ^ (format in erpo_torchrl/envs/minigrid_grid.py)."""
