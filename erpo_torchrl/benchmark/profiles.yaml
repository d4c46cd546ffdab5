# The frame budgets of the benchmark's cells (erpo bench run --profile NAME), per family and
# algorithm kind: erpo (ERPO's default and the paper's literal rule), tabular (Q-learning,
# Q-learning-B) and deep (every TorchRL deep baseline; a -B variant's level-0 pretraining comes
# on top, as its hyperparameter file says). A family's own entry replaces the default's kinds,
# and a family outside this file may declare its own (budgets of erpo_torchrl.families'
# declare_family); a kind that neither gives takes the default's.
# A cell stops early once its greedy policy has stayed converged for stable_share of its budget.
quick:
  description: a test of the pipeline (a few minutes here); says nothing about speed
  seeds: {erpo: 2, tabular: 2, deep: 1}
  stable_share: 0.25
  budgets:
    default: {erpo: 15000, tabular: 15000, deep: 4096}

standard:
  description: >-
    the committed benchmark (docs/results.md): every deep budget twice the paper's ERPO column
    for the family, ERPO and the tabular references the same; about 4 hours here with --jobs 2,
    run in chunks of families
  seeds: {erpo: 5, tabular: 5, deep: 2}
  stable_share: 0.25
  budgets:
    default: {erpo: 500000, tabular: 500000, deep: 500000}  # a family that gives none
    WallsLava: {erpo: 400000, tabular: 400000, deep: 400000}
    CliffWalking: {erpo: 360000, tabular: 360000, deep: 360000}
    Taxi: {erpo: 400000, tabular: 400000, deep: 400000}
    DistributionShift: {erpo: 40000, tabular: 40000, deep: 200000}
    FrozenLake: {erpo: 500000, tabular: 500000, deep: 500000}

paper:
  description: >-
    the paper's budgets: its largest timesteps of Table 1 per family for the deep baselines,
    twice its ERPO column for ERPO and the tabular references; meant for a bigger machine or a
    Ray cluster, not run here
  seeds: {erpo: 5, tabular: 5, deep: 3}
  stable_share: 0.25
  budgets:
    default: {erpo: 500000, tabular: 500000, deep: 10000000}  # a family that gives none
    WallsLava: {erpo: 400000, tabular: 400000, deep: 10000000}
    CliffWalking: {erpo: 360000, tabular: 360000, deep: 10000000}
    Taxi: {erpo: 400000, tabular: 400000, deep: 50000000}
    DistributionShift: {erpo: 40000, tabular: 40000, deep: 5000000}
    FrozenLake: {erpo: 500000, tabular: 500000, deep: 1000000}
