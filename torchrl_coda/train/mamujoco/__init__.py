"""The MaMuJoCo experiment: offline MADDPG+BC runs on a vault, with or without (guided) synthetic data.

* :mod:`~torchrl_coda.train.mamujoco.run`: one run, :func:`train_mamujoco` (what
  ``examples/mamujoco_train.py`` runs), re-exported here with its public names as before;
* :mod:`~torchrl_coda.train.mamujoco.config`: :class:`MaMuJoCoTrainConfig`, :func:`arm_name`, :func:`run_dir`;
* :mod:`~torchrl_coda.train.mamujoco.env`: the vault as windows and the env helpers;
* :mod:`~torchrl_coda.train.mamujoco.diffusion`: the diffusion model's fit, once per dataset;
* :mod:`~torchrl_coda.train.mamujoco.sweep` / :mod:`~torchrl_coda.train.mamujoco.sweep_ray`: the grid
  of runs, locally or on Ray;
* :mod:`~torchrl_coda.train.mamujoco.summary`, :mod:`~torchrl_coda.train.mamujoco.summary_tables`,
  :mod:`~torchrl_coda.train.mamujoco.summary_plots`, :mod:`~torchrl_coda.train.mamujoco.paired`: the
  comparison's numbers, Markdown and figures;
* :mod:`~torchrl_coda.train.mamujoco.diagnostics`: the evaluation with a limited GRU context;
* :mod:`~torchrl_coda.train.mamujoco.stalls`: what a failed episode is (a closed-loop fixed point?),
  how far its states lie from the data, and a handoff between two actors.

Only the run (and what it imports) is loaded here; import the sweep and summary modules by name.
"""

from torchrl_coda.train.mamujoco.run import *  # noqa: F401,F403 (the run's public names, as before)
from torchrl_coda.train.mamujoco.run import CHECKPOINT_FORMAT, _Run, code_version  # noqa: F401
from torchrl_coda.train.mamujoco.run import __all__  # noqa: F401
