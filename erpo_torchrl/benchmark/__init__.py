"""The benchmark of the paper's Table 1 and Figures 2-6, against the exact optimum: its cells
(:mod:`~erpo_torchrl.benchmark.cells`), the paper's own numbers
(:mod:`~erpo_torchrl.benchmark.paper`) and the report (:mod:`~erpo_torchrl.benchmark.report`);
``erpo bench run`` and ``erpo bench report`` on the command line."""
