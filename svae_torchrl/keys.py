"""The one place for TensorDict keys shared by environments, replay buffers, modules and losses.

Layout of a batch of trajectory windows (TorchRL's convention: time is the last batch dimension)::

    TensorDict(batch_size=[B, T])
        "state":            float [B, T, state_dim]   s_t (197-D DeepMimic state, phase first)
        "action":           float [B, T, action_dim]  a_t (36-D PD targets)
        "skill_id":         int64 [B, T]              which skill the window was recorded from
        ("next", "state"):  float [B, T, state_dim]   s_t+1

Layout of a composition batch, read by every loss in :mod:`svae_torchrl.cvae.objectives`::

    TensorDict(batch_size=[B])
        "complex":    window batch, batch_size [B, T_c]      one window of the complex skill per row
        "subskills":  window batch, batch_size [B, M, T_s]   M windows per row, one per subskill, always in
                                                           the same subskill order (row b, slot i = subskill i)

Row ``b`` pairs one complex window with one window of each of its M subskills; ``T_c`` and ``T_s`` may differ.
A loss that only reconstructs (``CVAELoss(reconstruct=("complex",))``) needs only the ``"complex"`` entry, so a
plain window batch ``w`` is used as ``TensorDict({"complex": w}, batch_size=w.batch_size[:1])``.

Entries written by the modules (:mod:`svae_torchrl.cvae.modules`) into a window batch [..., T]. The encoder's
posterior is one per window; it is repeated (expanded, not copied) over T so it can live next to per-step
entries:

    "z_loc", "z_scale":       [..., T, latent_dim]   q(z | s_1:T) = N(z_loc, z_scale^2), same at every t
    "z":                      [..., T, latent_dim]   the latent the decoders are conditioned on (per window)
    "action_loc", "action_scale":  [..., T, action_dim]   pi(a_t | s_t, z) = N(action_loc, action_scale^2)
    "next_state_loc", "next_state_scale":  [..., T, K, state_dim]   P(s_t+1 | s_1:t, z), a mixture of K
    "next_state_logits":      [..., T, K]            diagonal Gaussians with these component logits (K=1: one)
    "q_v_loc", "q_v_scale":   [..., T, latent_dim]   Q_alpha(V | tau~) of eq. 6, same at every t
"""

from __future__ import annotations

STATE = "state"
ACTION = "action"
NEXT = "next"
NEXT_STATE = (NEXT, STATE)
SKILL_ID = "skill_id"

COMPLEX = "complex"
SUBSKILLS = "subskills"

Z_LOC = "z_loc"
Z_SCALE = "z_scale"
Z = "z"
ACTION_LOC = "action_loc"
ACTION_SCALE = "action_scale"
NEXT_STATE_LOC = "next_state_loc"
NEXT_STATE_SCALE = "next_state_scale"
NEXT_STATE_LOGITS = "next_state_logits"
Q_V_LOC = "q_v_loc"
Q_V_SCALE = "q_v_scale"

# Entries of collected demonstrations (``scripts/collect_demos.py``), one per step, beside the window keys.
EPISODE_ID = "episode_id"  # int64 [..., T], which episode of its skill (seeds it, orders the storage)
EXPERT_ID = "expert_id"  # int64 [..., T], index into mjhumanoid.experts.acting.EXPERTS
SEED = "seed"  # int64 [..., T], the collection seed
CLIP_TIME = "clip_time"  # float [..., T, 1], clip time of s_t in seconds
ROOT_ASSIST = "root_assist"  # float [..., T, 6], root-assist force (N) and torque (N m) held over step t
# float [..., 1], beside an action: the factor on the root assist's wrench the env applies from that step on (the
# assist curriculum of svae_torchrl.rl.ppo; read by the batched env, whose rows it sets alike)
ROOT_ASSIST_SCALE = "root_assist_scale"
STEP_COUNT = "step_count"  # int64 [..., T, 1], steps since the episode began
# The expert's clean action at s_t, float [..., T, action_dim], beside the noisy "action" the env executed, while
# collecting with --stored_action expert (the dataset stores it as "action").
EXPERT_ACTION = "expert_action"
