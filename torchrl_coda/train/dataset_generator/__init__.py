"""The MATD3 dataset generator: train MATD3 online on MaMuJoCo, then record Poor/Medium/Good/Replay vaults.

* :mod:`~torchrl_coda.train.dataset_generator.collect`: the training phase, :func:`collect` and the
  command line (``python -m torchrl_coda.train.dataset_generator.collect``);
* :mod:`~torchrl_coda.train.dataset_generator.config`: :class:`CollectConfig`, the run's settings;
* :mod:`~torchrl_coda.train.dataset_generator.env`: the seeded envs, rollouts and evaluation;
* :mod:`~torchrl_coda.train.dataset_generator.record`: the snapshot selection and the vault writing;
* :mod:`~torchrl_coda.train.dataset_generator.behaviour`: the MATD3 behaviour learner.

The sub-modules are not imported here (``import torchrl_coda.train`` stays light); import them by name.
"""
