"""The humanoid's TorchRL layer: the batched ``EnvBase`` (:mod:`.envs`), demonstration collection (:mod:`.collect`),
the on-disk datasets (:mod:`.data`), Ray scale-out (:mod:`.ray_backend`) and PPO for the experts (:mod:`.ppo`).

It knows nothing of the CVAE: :mod:`svae_torchrl.cvae` and :mod:`svae_torchrl.reproduce` build on it, not the other
way round.
"""
