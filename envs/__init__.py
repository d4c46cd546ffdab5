"""Layout files of the environment families, shipped as the package data erpo_torchrl.layouts."""
