"""Configuration of the tiny VLA family, saved beside every checkpoint."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

KINDS = ("ar", "oft", "flow")
READOUTS = ("expected", "argmax")


@dataclass
class TinyConfig:
    """One tiny VLA. ``kind``: ``ar`` (OpenVLA-like), ``oft`` (OpenVLA-OFT-like), ``flow``
    (pi0-like). Action and proprio statistics come from the training data."""

    kind: str
    vocab: list[str]
    cameras: tuple[str, ...] = ("agentview",)
    image_size: int = 64
    patch_size: int = 8
    width: int = 96
    vit_depth: int = 3
    depth: int = 4
    heads: int = 4
    expert_width: int = 72
    max_words: int = 20
    action_dim: int = 4
    proprio_dim: int = 4
    chunk: int = 1
    bins: int = 256
    # ar: how each decoded token's distribution becomes the action executed: "expected", the
    # probability-weighted mean of its bin centres, or "argmax", the greedy bin's centre
    # (OpenVLA's). The token fed back to the next step is the greedy one either way.
    action_readout: str = "expected"
    embed_dim: int = 64
    flow_steps: int = 5
    # ar and oft: the prefix ([BOS,] vision, words) attends bidirectionally (a prefix LM), so
    # that the visual tokens read the instruction; False is OpenVLA's causal mask
    prefix_lm: bool = False
    action_q01: list[float] = field(default_factory=lambda: [-1.0] * 4)
    action_q99: list[float] = field(default_factory=lambda: [1.0] * 4)
    proprio_mean: list[float] = field(default_factory=lambda: [0.0] * 4)
    proprio_std: list[float] = field(default_factory=lambda: [1.0] * 4)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        if self.kind not in KINDS:
            raise ValueError(f"unknown tiny VLA kind {self.kind!r}; known: {', '.join(KINDS)}")
        if self.action_readout not in READOUTS:
            raise ValueError(f"unknown action_readout {self.action_readout!r}; known: "
                             f"{', '.join(READOUTS)}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def emitted_tokens(self) -> int:
        """The tokens a tiny-ar emits per prediction: every dimension of every chunk step."""
        return self.chunk * self.action_dim

    @property
    def head_dim(self) -> int:
        return self.width // self.heads

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        return d

    @classmethod
    def defaults(cls, kind: str, vocab: list[str]) -> TinyConfig:
        """The shipped architectures: all three see both cameras and the proprio state (at 64
        pixels the agentview alone cannot place the fingers within a grasp's tolerance); ar
        predicts one action, oft and flow chunks of 4; ar and oft read under the prefix-LM
        mask (flow's prefix is bidirectional already)."""
        return cls(kind, vocab, cameras=("agentview", "wrist"), chunk=1 if kind == "ar" else 4,
                   prefix_lm=kind in ("ar", "oft"))
