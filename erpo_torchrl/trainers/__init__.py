"""Trainers and their hooks."""

from erpo_torchrl.trainers.erpo import ERPOOptimizationStepper, ERPOTrainer
from erpo_torchrl.trainers.evaluation import ExactEvaluation, is_converged

__all__ = ["ERPOOptimizationStepper", "ERPOTrainer", "ExactEvaluation", "is_converged"]
