"""The encoder's configuration: stored in every checkpoint beside the weights."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..configs import check_float, check_int, check_type, from_known_keys
from ..errors import InputError
from ..features.actions import Kinematics
from ..features.motion import FEATURE_SETS, feature_dim

ARCHS = ("bigru", "gru", "lstm", "transformer")
POOLINGS = ("mean", "mean_last", "mean_ends")
SLOT_INPUTS = ("pooled", "heading")
SLOT_HEADING_COLUMNS = ("sin_theta", "cos_theta")  # what a slot_input "heading" slot reads of the last row


# upper bounds of the size fields (a config of the user's or a damaged one must not allocate
# gigabytes before it is refused): far above anything trained here, far below a machine's memory
SIZE_LIMITS = {"hidden_size": 8192, "num_layers": 64, "head_hidden": 16384, "heading_hidden": 16384,
               "embed_dim": 8192, "d_model": 8192, "nhead": 256, "dim_feedforward": 65536, "max_len": 1_000_000}


@dataclass(frozen=True)
class EncoderConfig:
    """BITE (``arch="bigru"``) and the ablation encoders share pooling and head.

    The recurrent encoders have ``num_layers`` layers of ``hidden_size`` units per
    direction (Eq. 9: the Bi-GRU's per-step output is 2 x 256 = 512). The Transformer has
    ``num_layers`` encoder layers of width ``d_model`` with sinusoidal positions.
    """

    arch: str = "bigru"
    feature_set: str = "7d"
    hidden_size: int = 256  # d_h of Eq. (9)
    num_layers: int = 2
    head_hidden: int = 256  # W_1 of Eq. (11): 512 -> 256
    embed_dim: int = 128  # W_2 of Eq. (11): 256 -> 128
    d_model: int = 256  # transformer only
    nhead: int = 4  # transformer only
    dim_feedforward: int = 512  # transformer only
    dropout: float = 0.0
    max_len: int = 4096  # transformer positional table
    # mean: Eq. (10); mean_last: [Eq. (10); output at the last step] (causal encoders); mean_ends:
    # [Eq. (10); forward direction's last output; backward direction's first] (bigru)
    pooling: str = "mean"
    step_length: float = 0.25  # the kinematics the features were computed with
    turn_angle_deg: float = 15.0
    # a low-weight slot of z for the end heading (issue 10): with heading_dims = k > 0, z is
    # [sqrt(1 - s^2) u / |u|, s v / |v|], v = W_4 sigma(W_3 sg(h-bar) + b_3) + b_4 of size k
    # (sg: stop-gradient, so the slot never reshapes the memory) and s = heading_scale. Cosine
    # similarity sees the slot at weight s^2; a standardised linear read-out sees it fully.
    # Training asks v / |v| for the 24 end-heading classes' scores (summary_targets
    # heading_class), so k is 24 there
    heading_dims: int = 0
    heading_hidden: int = 64
    heading_scale: float = 0.1
    # what the slot's W_3 reads: "pooled" (sg(h-bar), as above) or "heading": the last input
    # row's (sin theta, cos theta), the heading the features integrate (the odometry's, on a
    # robot), so that the recurrence need not carry the heading to the slot's precision (issue 56)
    slot_input: str = "pooled"

    def __post_init__(self):
        check_type("encoder", "arch", self.arch, str)
        check_type("encoder", "feature_set", self.feature_set, str)
        if self.arch not in ARCHS:
            raise InputError(f"unknown architecture {self.arch!r} (choose from {', '.join(ARCHS)})")
        check_type("encoder", "pooling", self.pooling, str)
        if self.pooling not in POOLINGS:
            raise InputError(f"unknown pooling {self.pooling!r} (choose from {', '.join(POOLINGS)})")
        if self.pooling == "mean_last" and self.arch not in ("gru", "lstm"):
            raise InputError(f"pooling mean_last is for the causal encoders (gru, lstm), not {self.arch!r}: "
                             "there only the last step has seen the whole path")
        if self.pooling == "mean_ends" and self.arch != "bigru":
            raise InputError(f"pooling mean_ends is for the bigru, not {self.arch!r}: it takes each direction's "
                             "output at the step where that direction has seen the whole path")
        if self.feature_set not in FEATURE_SETS:
            raise InputError(f"unknown feature set {self.feature_set!r} (choose from {', '.join(FEATURE_SETS)})")
        self._check_numbers()
        check_type("encoder", "slot_input", self.slot_input, str)
        if self.slot_input not in SLOT_INPUTS:
            raise InputError(f"unknown slot_input {self.slot_input!r} (choose from {', '.join(SLOT_INPUTS)})")
        if self.slot_input == "heading" and not (self.heading_dims and
                                                 set(SLOT_HEADING_COLUMNS) <= set(FEATURE_SETS[self.feature_set])):
            raise InputError(f"slot_input heading needs a heading slot (heading_dims > 0) and a feature set with "
                             f"{' and '.join(SLOT_HEADING_COLUMNS)} columns (7d, 3d, 7d_cmd), not {self.feature_set!r}")

    def _check_numbers(self) -> None:
        """Sizes and kinematics by type and range: a checkpoint's config.json with
        ``hidden_size: "256"`` or ``-5`` is refused by name, not by a torch traceback."""
        for name, high in SIZE_LIMITS.items():  # checked before any weight is allocated
            check_int("encoder", name, getattr(self, name), low=1, high=high)
        check_int("encoder", "heading_dims", self.heading_dims, low=0, high=360)
        check_float("encoder", "heading_scale", self.heading_scale, low=0, high=1, low_open=True, high_open=True)
        check_float("encoder", "dropout", self.dropout, low=0, high=1, high_open=True)
        check_float("encoder", "step_length", self.step_length, low=0, low_open=True)
        check_float("encoder", "turn_angle_deg", self.turn_angle_deg, low=0, high=180, low_open=True)
        if self.arch == "transformer" and self.d_model % self.nhead:
            raise InputError(f"encoder option d_model ({self.d_model}) must be a multiple of nhead ({self.nhead})")

    @property
    def input_dim(self) -> int:
        return feature_dim(self.feature_set)

    @property
    def pooled_dim(self) -> int:
        """Size of the pooled vector h-bar (Eq. 10; twice the step output with ``mean_last`` or
        ``mean_ends``, whose two end outputs of ``hidden_size`` each make one step output)."""
        return self.step_dim * (1 if self.pooling == "mean" else 2)

    @property
    def step_dim(self) -> int:
        """Size of the backbone's per-step output."""
        if self.arch == "transformer":
            return self.d_model
        return self.hidden_size * (2 if self.arch == "bigru" else 1)

    @property
    def slot_columns(self) -> tuple[int, ...] | None:
        """Columns of the feature row a ``slot_input: heading`` slot reads (None: it reads h-bar)."""
        if self.slot_input != "heading":
            return None
        return tuple(FEATURE_SETS[self.feature_set].index(c) for c in SLOT_HEADING_COLUMNS)

    OUTPUTS = ("z", "u", "hidden", "pooled", "pooled_slot")

    @property
    def z_dim(self) -> int:
        """Size of z: ``embed_dim`` plus the heading slot's ``heading_dims``."""
        return self.embed_dim + self.heading_dims

    @property
    def z_scales(self) -> tuple[float, float]:
        """Norms of z's two parts, (sqrt(1 - s^2), s); (1, 0) without a heading slot."""
        if not self.heading_dims:
            return 1.0, 0.0
        s = self.heading_scale
        return float((1.0 - s * s) ** 0.5), float(s)

    def output_dim(self, name: str) -> int:
        """Size of one of the encoder's outputs: ``z``/``u`` (Eq. 11-12), ``hidden``, ``pooled`` (Eq. 10)."""
        dims = {"z": self.z_dim, "u": self.z_dim, "hidden": self.head_hidden, "pooled": self.pooled_dim,
                "pooled_slot": self.pooled_dim + self.heading_dims}
        if name not in dims:
            raise InputError(f"unknown encoder output {name!r} (choose from {', '.join(dims)})")
        if name == "pooled_slot" and not self.heading_dims:
            raise InputError("encoder output pooled_slot needs an encoder with a heading slot (heading_dims > 0)")
        return dims[name]

    @property
    def kinematics(self) -> Kinematics:
        """The lattice the encoder's features were computed on."""
        return Kinematics(self.step_length, self.turn_angle_deg)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "EncoderConfig":
        return from_known_keys(cls, d, "encoder")
