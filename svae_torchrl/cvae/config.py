"""The training configuration: one typed, documented dataclass, read from ``--key value`` flags and config files.

The defaults are a quick preset that trains at a useful rate on a 2-core CPU; every field is documented where
it is declared, and its annotation is its type and bound (:mod:`svae_torchrl.config_cli` turns both into the
command line). ``TrainConfig.from_args(["--objective", "nonvariational_mi", "--steps", "200"])`` gives the
defaults with those two fields replaced; ``python -m svae_torchrl.cvae.training --config run.json --steps 600`` reads
a file of fields (:func:`~svae_torchrl.config_cli.write_config_file` writes one) with the flags on top. Types and
bounds are checked the same way for every source; unknown keys are rejected with the known ones listed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, ClassVar

from mjhumanoid.catalogue import load_catalogue
from svae_torchrl.arg_types import one_of
from svae_torchrl.config_cli import (
    ConfigParser,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    check_fields,
)
from svae_torchrl.cvae.modules import EncoderConfig, PolicyConfig, WaveNetConfig
from svae_torchrl.cvae.modules.state_layout import DEEPMIMIC_PHASE
from svae_torchrl.cvae.objectives._composition import TAU_SOURCES

OBJECTIVES = ("cvae", "variational_mi", "nonvariational_mi", "composition_kl")
LOGGERS = ("csv", "tensorboard")
WINDOW_GROUPS = ("complex", "subskills")
Objective = Annotated[str, one_of(OBJECTIVES, "objective")]
TauSource = Annotated[str, one_of(TAU_SOURCES, "tau_source")]
WindowGroup = Annotated[str, one_of(WINDOW_GROUPS, "window group")]
LoggerName = Annotated[str, one_of(LOGGERS, "logger")]


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on; saved in every checkpoint."""

    #: Fields that go back to their default when a later source (file, flags) sets the other without them: a new
    #: complex skill brings its own subskills (svae_torchrl.config_cli).
    FOLLOWS: ClassVar[Mapping[str, str]] = {"subskills": "complex_skill"}

    # What to optimise (paper section 2-3; "composition_kl" is ours, not the paper's).
    objective: Objective = "cvae"  # cvae (eq. 1), variational_mi (eq. 6), nonvariational_mi (eq. 7), composition_kl
    complex_skill: str = "spinkick"  # a composite skill of motions/catalogue.json
    subskills: tuple[str, ...] = ()  # its subskills, in batch order; () = the catalogue's list for complex_skill
    reconstruct: tuple[WindowGroup, ...] = WINDOW_GROUPS  # window groups eq. 1 reconstructs
    lmbda: NonNegativeFloat = 0.1  # the paper's lambda: weight of the shaping term (MI bound or composition KL)
    beta: NonNegativeFloat = 1.0  # weight of eq. 1's KL(q(z|s) || N(0, I)); 1 is the paper's CVAE
    tau_source: TauSource = "subskill_sum"  # MI objectives: tau~ generated from V ("subskill_sum") or from the
    # complex window's posterior ("complex_posterior", the paper's text; I(V; tau~) = 0 then: see TrajectoryMILoss)
    num_samples: PositiveInt = 1  # N draws of (z_1:M, V, tau~) per row in the MI bound

    # Data.
    data: str = ""  # demonstrations root (svae_torchrl.rl.data.DemoWindows); "" = clip-tracking rollouts (below)
    tracking_episodes: PositiveInt = 8  # without --data: episodes per skill of clip-PD tracking in mjhumanoid (RSI)
    tracking_steps: PositiveInt = 90  # without --data: control steps per tracking episode at most (30 Hz)
    complex_window: PositiveInt = 16  # T_c: transitions per complex-skill window
    subskill_window: PositiveInt = 16  # T_s: transitions per subskill window
    batch_size: PositiveInt = 16  # rows per composition batch (one complex + M subskill windows each)
    normalize_states: bool = True  # networks read states less the training data's per-dim mean, over its std
    state_std_floor: PositiveFloat = 0.05  # floor of that std (state units), for dims nearly constant in the data

    # The decoder trained the way it is used (svae_torchrl/cvae/objectives/cvae.py, modules/wavenet.py, issue 12).
    rollout_weight: NonNegativeFloat = 10.0  # weight of the free-running term: MSE (state stds) of the decoder's
    # own cached rollout over each reconstructed window, from its first state under its z; 0 = teacher forcing
    # only (paper)
    rollout_noise: NonNegativeFloat = 0.05  # std of the Gaussian noise added to every fed-back state of that
    # rollout (state stds): the decoder learns to steer back from states off the demonstrations
    normalize_deltas: bool = True  # the decoder predicts (s_t+1 - s_t - mean) / std with the deltas' own mean and
    # std, fitted once to the training demonstrations like the state normaliser (false: deltas over the state std)
    delta_std_floor: PositiveFloat = 1e-3  # floor of that std (state units), for entries that barely move per step
    decoder_reads_phase: bool = True  # the state decoder reads the phase entry of its input states (false: it
    # does not, so the clip phase, the experts' plan, reaches it only through z; the phase is still predicted and
    # advanced, and the policy still reads it)
    valid_states: bool = True  # generated states are projected onto valid DeepMimic states in every rollout
    # (training, tau~, evaluation): unit link quaternions with w >= 0, predicted phase wrapped to [0, 1), phase
    # deltas wrapped to [-0.5, 0.5); needs the 197-D state (false for other data: no projection)

    # Model sizes.
    latent_dim: PositiveInt = 16  # dimension of z
    encoder_hidden: PositiveInt = 64  # BiLSTM units per direction (encoder and Q_alpha)
    attention_size: PositiveInt = 32  # width of the attention scorer
    wavenet_channels: PositiveInt = 32  # residual and skip channels of the state decoder
    wavenet_dilations: tuple[PositiveInt, ...] = (1, 2, 4, 8)  # one dilation stack (kernel 2: receptive field 16)
    num_mixtures: PositiveInt = 1  # Gaussian components per next state
    policy_hidden: tuple[PositiveInt, ...] = (128, 128)  # policy MLP hidden layers

    # Optimisation.
    seed: NonNegativeInt = 0  # seeds torch, numpy, python's random and the window samplers
    lr: PositiveFloat = 1e-3  # Adam learning rate
    max_grad_norm: NonNegativeFloat = 10.0  # gradient-norm clip; 0 disables
    steps: PositiveInt = 300  # optimiser steps in all (a resumed run continues up to this)

    # Held-out protocol (svae_torchrl.cvae.batches.SkillSplit, svae_torchrl.cvae.evaluate): episode splits, falls,
    # evaluation windows, model selection, the zero-shot and bootstrap protocols.
    test_fraction: PositiveFloat = 0.25  # share of each skill's episodes held out as the test split (never trained on
    #   or selected on; every reported generation MSE is on it)
    validation_fraction: PositiveFloat = 0.25  # share held out for model selection (validation generation MSE)
    split_seed: NonNegativeInt = 0  # seeds the episode split; the same for every training seed, so seeds pair
    fall_margin: NonNegativeInt = 15  # steps cut from the end of an episode that ends in a fall (0.5 s: already
    #   going down)
    train_on_complex: bool = True  # false = zero-shot protocol: no complex-skill demo reaches training or
    #   model selection (selected on the subskills' validation windows); the complex slot of each batch row
    #   holds pooled subskill windows
    control_subskills: tuple[str, ...] = ()  # the zero-shot control: a wrong subskill set (held-out demos)
    init_from: str = ""  # checkpoint whose model weights (normaliser included) start this run (bootstrap)
    eval_interval: NonNegativeInt = 50  # evaluate on the test and validation windows every this many steps
    eval_windows: PositiveInt = 64  # at most this many non-overlapping held-out windows per skill per evaluation
    #   (horizon = the encoded window, complex_window)
    physics_eval: bool = True  # also run the policy in mjhumanoid physics (needs 197-D states, 36-D actions)
    log_interval: NonNegativeInt = 10  # log training losses every this many steps
    grad_share_interval: NonNegativeInt = 50  # log each loss term's share of the encoder gradient every this many
    #   steps (0: never); one measurement costs about a step (a backward pass per term), so it is sparse
    checkpoint_interval: NonNegativeInt = 50  # write out_dir/checkpoint.pt every this many steps (and at the end)
    out_dir: str = "runs/default"  # checkpoint and logs (out_dir/logs/scalars/*.csv)
    logger: LoggerName = "csv"  # "csv" (torchrl CSVLogger) or "tensorboard" (needs the tensorboard package)
    progress: bool = True  # tqdm progress bar
    resume: bool = False  # continue from out_dir/checkpoint.pt (config must match, steps may grow)
    overwrite: bool = False  # start afresh in an out_dir holding an earlier run (the files a run writes go: its
    #   checkpoints, final_eval.json and log files; anything else in the folder stays)

    def __post_init__(self) -> None:
        check_fields(self)  # each field's type and bound, as its annotation says
        catalogue = load_catalogue()
        if self.complex_skill not in catalogue:
            raise ValueError(f"complex_skill {self.complex_skill!r} is not in the catalogue: {sorted(catalogue)}")
        if not self.subskills:
            if not catalogue[self.complex_skill].subskills:
                raise ValueError(f"complex_skill {self.complex_skill!r} has no subskills in the catalogue; "
                                 "pass --subskills a,b,c")
            object.__setattr__(self, "subskills", catalogue[self.complex_skill].subskills)
        unknown = [s for s in self.subskills if s not in catalogue]
        if unknown:
            raise ValueError(f"subskills {unknown} are not in the catalogue: {sorted(catalogue)}")
        if not self.reconstruct:
            raise ValueError(f"reconstruct must name 'complex' and/or 'subskills', got {self.reconstruct}")
        if self.complex_window < 2 and self.objective in ("variational_mi", "nonvariational_mi"):
            raise ValueError("the MI objectives need complex_window >= 2 to generate tau~")
        if self.test_fraction + self.validation_fraction >= 1:
            raise ValueError(f"need test_fraction + validation_fraction < 1; got "
                             f"{self.test_fraction}, {self.validation_fraction}")
        unknown_controls = [s for s in self.control_subskills if s not in catalogue]
        if unknown_controls:
            raise ValueError(f"control_subskills {unknown_controls} are not in the catalogue: {sorted(catalogue)}")
        if not self.wavenet_dilations or not self.policy_hidden:
            raise ValueError("wavenet_dilations and policy_hidden must be non-empty lists of positive integers")

    # ---- the module configs these sizes describe ----------------------------------------------------------
    def encoder_config(self) -> EncoderConfig:
        return EncoderConfig(hidden_size=self.encoder_hidden, attention_size=self.attention_size)

    def wavenet_config(self) -> WaveNetConfig:
        return WaveNetConfig(residual_channels=self.wavenet_channels, skip_channels=self.wavenet_channels,
                             dilations=self.wavenet_dilations, num_mixtures=self.num_mixtures,
                             unread_inputs=() if self.decoder_reads_phase else (DEEPMIMIC_PHASE,))

    def policy_config(self) -> PolicyConfig:
        return PolicyConfig(hidden_sizes=self.policy_hidden)

    def skills(self) -> tuple[str, ...]:
        """The complex skill, then its subskills: the order of skill ids."""
        return (self.complex_skill, *self.subskills)

    def to_dict(self) -> dict[str, object]:
        """Plain types only (str, int, float, bool, tuples), so it loads with ``torch.load(weights_only=True)``."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, object]) -> TrainConfig:
        return cls(**values)

    @classmethod
    def from_args(cls, argv: Sequence[str], base: TrainConfig | None = None) -> TrainConfig:
        """``base`` (default: the defaults) with ``--key value`` / ``--key=value`` overrides (and ``--config FILE``).

        Keys are the fields (snake_case); tuples are comma-separated (``--subskills kick,spin``); a bool key
        given with no value means true (``--resume``). Raises :class:`~svae_torchrl.config_cli.ConfigError` (a
        ValueError) naming the key for a usage error.
        """
        return ConfigParser(cls).parse(argv, base)[0]
