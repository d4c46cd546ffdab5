"""Layouts of the WallsLava family: W wall, . floor, L lava, G goal, start > v < ^ (format in erpo_torchrl/envs/minigrid_grid.py)."""
