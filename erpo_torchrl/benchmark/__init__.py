"""The benchmarks behind ``erpo bench``.

- The paper's Table 1 and Figures 2-6 against the exact optimum: its cells
  (:mod:`~erpo_torchrl.benchmark.cells`), the paper's own numbers
  (:mod:`~erpo_torchrl.benchmark.paper`) and the report (:mod:`~erpo_torchrl.benchmark.report`):
  ``erpo bench run`` and ``erpo bench report`` (:mod:`~erpo_torchrl.benchmark.commands`).
- Speed, measured side by side in one run: ERPO's data path
  (:mod:`~erpo_torchrl.benchmark.throughput`, ``erpo bench throughput``), the baselines
  against SB3 (:mod:`~erpo_torchrl.benchmark.speed`, ``erpo bench baselines``), checkpoints
  (:mod:`~erpo_torchrl.benchmark.checkpoint`, ``erpo bench checkpoint``) and Ray
  (:mod:`~erpo_torchrl.benchmark.ray_scaling`, ``erpo bench ray``).
"""
