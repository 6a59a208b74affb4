"""Skill-composition trajectory CVAE in TorchRL, in three layers with dependencies pointing one way:

- :mod:`svae_torchrl.rl`: the humanoid as TorchRL envs, collectors, datasets, Ray, PPO for experts;
- :mod:`svae_torchrl.cvae`: the CVAE's modules, objectives (eqs. 1, 6, 7 and ours), training and evaluation;
- :mod:`svae_torchrl.reproduce`: the paper's experiment: presets, pipeline, results, figures, videos, report.

Shared by all three: :mod:`.keys` (TensorDict keys), :mod:`.config_cli` and :mod:`.arg_types` (the one config
parser), :mod:`.safe_files` and :mod:`.checkpoint` (file I/O that never unpickles).
"""
