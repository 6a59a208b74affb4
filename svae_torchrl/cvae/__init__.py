"""The paper's model: the trajectory CVAE's modules (:mod:`.modules`), its objectives as TorchRL ``LossModule``\\ s
(:mod:`.objectives`: eq. 1, eq. 6, eq. 7 and composition_kl), demo-window batches (:mod:`.batches`), the training
loop (:mod:`.training`, config in :mod:`.config`) and evaluation (:mod:`.evaluate`).

Reads demonstrations through :mod:`svae_torchrl.rl.data`; :mod:`svae_torchrl.reproduce` builds on it.
"""
