"""The shared condition classifier of the paper (Table 3; RL_b's critic per Table 4).

One network answers every condition query of a tree: the image encoder runs once per image,
each query is one token id of a small text encoder, and an actor head gives logits
(FAILURE, SUCCESS) for every (image, query) pair. Preprocessing lives in the model, so it takes
raw uint8 HWC images (and the exported ONNX graph does too).

| part | layers |
|---|---|
| image encoder | Conv2d(3,64,k3,s3)+ReLU, Conv2d(64,64,k3,s1)+ReLU, Flatten, Linear(d_flat,64) |
| image encoder, ``image_encoder="pooled"`` (not the paper's) | Conv2d(3,32,k3,s3)+ReLU, Conv2d(32,64,k3,s1,p1)+ReLU, Conv2d(64,64,k3,s2,p1)+ReLU, Conv2d(64,64,k3,s1,p1)+ReLU, [max; mean] over the positions, Linear(128,64) |
| text encoder | Embedding(V,32) -> Linear(32,32) |
| actor | Linear(96,64)+ReLU -> Linear(64,2) |
| critic | Linear(64,64)+ReLU -> Linear(64,1) on the image feature (``critic="image"``, RL_f) or Linear(96,64)+ReLU -> Linear(64,1) on image+query (``critic="image_query"``, RL_b) |

All linear layers and the embedding get orthogonal initialisation, as in the paper.

Table 3's encoder flattens its feature map into one linear layer, so what it learns about a thing
at one place of the image (the agent beside a hole) says nothing about the same thing elsewhere:
every position is learned from its own labels. The ``pooled`` encoder is translation-invariant
instead: four convolutions see about 27 pixels around each place (three 8-pixel tiles of a 64x64
FrozenLake 8x8 frame), and their maximum and mean over all places are the image feature. It has
109,154 deployed weights at any image size (Table 3: 1,525,090 at 64x64) and about the same
multiply-adds (17.4 million per 64x64 image against 15.6 million); docs/results.md measures it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from training import receptive_fields


MIN_IMAGE_SIZE = 9
"""The smallest side Table 3's encoder takes: its two 3x3 convolutions (the first of stride 3) leave one position."""
MAX_IMAGE_SIZE = 512
"""The classifier's largest input side: 117M weights (470 MB) at 512, 6.9M at the paper's 128."""
MAX_VOCAB_SIZE = 65_536
MAX_WIDTH = 4096
IMAGE_ENCODERS = ("table3", "pooled")
"""``table3``: the paper's (Table 3, the default); ``pooled``: translation-invariant (the module docstring)."""


@dataclass(frozen=True)
class ClassifierConfig:
    """Architecture of :class:`ConditionClassifier`; stored in every checkpoint."""

    vocab_size: int
    """Number of distinct condition queries (the tree's vocabulary)."""
    image_size: int = 128
    """Side of the square uint8 RGB input image."""
    image_dim: int = 64
    """Image feature size."""
    text_dim: int = 32
    """Query feature size."""
    hidden_dim: int = 64
    """Hidden width of the actor and critic heads."""
    critic: str = "image"
    """``image``: V(s) on the image feature (RL_f); ``image_query``: V(s, q) (RL_b)."""
    image_encoder: str = "table3"
    """One of :data:`IMAGE_ENCODERS`: ``table3`` (the paper's) or ``pooled``."""

    def __post_init__(self) -> None:
        if self.image_encoder not in IMAGE_ENCODERS:
            raise ValueError(f"image_encoder must be one of {IMAGE_ENCODERS}, got {str(self.image_encoder)[:40]!r}")
        # A checkpoint's config is read from a file: bound every size before a layer is allocated
        # (the flattened image feature grows with the square of the side: 16384 would ask for
        # 10^11 weights).
        for name, low, high in (("vocab_size", 1, MAX_VOCAB_SIZE), ("image_size", MIN_IMAGE_SIZE, MAX_IMAGE_SIZE),
                                ("image_dim", 1, MAX_WIDTH), ("text_dim", 1, MAX_WIDTH), ("hidden_dim", 1, MAX_WIDTH)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ValueError(f"{name} must be an integer from {low} to {high}, got {str(value)[:40]}")

    def to_dict(self) -> dict:
        return asdict(self)


def _after_stride3(size: int) -> int:
    """Positions left by the first convolution of either encoder (3x3, stride 3, unpadded)."""
    return (size - 3) // 3 + 1


def _conv_out(size: int) -> int:
    return _after_stride3(size) - 2


class GlobalPool(nn.Module):
    """``[B, C, side, side] -> [B, 2C]``: each channel's maximum over the positions, then its mean.

    Pooling windows as large as the map, not max / mean over axes: they export as ONNX MaxPool and
    AveragePool, which onnxruntime's shape inference (run before int8 quantization) follows, where
    it loses the shape of opset 18's ReduceMax.
    """

    def __init__(self, side: int):
        super().__init__()
        self.max = nn.MaxPool2d(side)
        self.mean = nn.AvgPool2d(side)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.max(x), self.mean(x)], dim=1).flatten(1)


def _pooled_side(size: int) -> int:
    return (_after_stride3(size) - 1) // 2 + 1  # then the padded stride-2 convolution


def build_image_encoder(config: ClassifierConfig) -> nn.Sequential:
    """uint8-scaled ``[B, 3, H, W]`` -> ``[B, image_dim]`` (the module docstring's two encoders)."""
    if config.image_encoder == "pooled":
        return nn.Sequential(
            nn.Conv2d(3, 32, kernel_size=3, stride=3), nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=3, padding=1), nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, padding=1), nn.ReLU(),
            GlobalPool(_pooled_side(config.image_size)),
            nn.Linear(2 * 64, config.image_dim),
        )
    side = _conv_out(config.image_size)
    return nn.Sequential(
        nn.Conv2d(3, 64, kernel_size=3, stride=3), nn.ReLU(),
        nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),
        nn.Flatten(),
        nn.Linear(64 * side * side, config.image_dim),
    )


class ConditionClassifier(nn.Module):
    """``forward(images) -> logits [B, V, 2]`` for uint8 images ``[B, H, W, 3]``."""

    def __init__(self, config: ClassifierConfig):
        super().__init__()
        if config.critic not in ("image", "image_query"):
            raise ValueError(f"critic must be 'image' or 'image_query', got {config.critic!r}")
        self.config = config
        self.image_encoder = build_image_encoder(config)
        self.query_embedding = nn.Embedding(config.vocab_size, config.text_dim)
        self.query_proj = nn.Linear(config.text_dim, config.text_dim)
        joint = config.image_dim + config.text_dim
        self.actor = nn.Sequential(nn.Linear(joint, config.hidden_dim), nn.ReLU(), nn.Linear(config.hidden_dim, 2))
        critic_in = config.image_dim if config.critic == "image" else joint
        self.critic = nn.Sequential(nn.Linear(critic_in, config.hidden_dim), nn.ReLU(), nn.Linear(config.hidden_dim, 1))
        self.register_buffer("query_ids", torch.arange(config.vocab_size), persistent=False)
        # Run Table 3's convolutions once per distinct 9x9 window (training.receptive_fields): the
        # same numbers for less arithmetic on tiled frames, on the CPU. Training turns it on
        # (prepare_model); off by default, and never while a graph is traced for export.
        self.distinct_windows = False
        self._init_orthogonal()

    def _init_orthogonal(self) -> None:
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Conv2d)):
                nn.init.orthogonal_(module.weight, gain=nn.init.calculate_gain("relu"))
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.Embedding):
                nn.init.orthogonal_(module.weight)
        # Small final layers: near-uniform decisions and values at the start (as in CleanRL).
        nn.init.orthogonal_(self.actor[-1].weight, gain=0.01)
        nn.init.orthogonal_(self.critic[-1].weight, gain=1.0)

    # --- pieces ------------------------------------------------------------------------------
    def encode_images(self, images: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """uint8 ``[B, H, W, 3]`` -> features ``[B, image_dim]``. Scaling happens here.

        ``rows`` (int64 ``[R]``): return the features of ``images[rows]``, ``[R, image_dim]``, from
        one encoder pass per image: callers pass each distinct image once and ``rows`` repeats it.
        """
        features = None
        if self.distinct_windows and self.config.image_encoder == "table3" and images.dtype == torch.uint8 \
                and images.device.type == "cpu" and not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()):
            features = receptive_fields.encode_table3(self.image_encoder, images)
        if features is None:
            x = images.permute(0, 3, 1, 2).float().div(255.0)
            features = self.image_encoder(x.contiguous(memory_format=torch.channels_last))
        return features if rows is None else features[rows]

    def encode_queries(self, query_ids: torch.Tensor | None = None) -> torch.Tensor:
        """Query ids ``[...]`` (default: the whole vocabulary) -> features ``[..., text_dim]``."""
        ids = self.query_ids if query_ids is None else query_ids
        return self.query_proj(self.query_embedding(ids))

    @staticmethod
    def pair_up(image_features: torch.Tensor, query_features: torch.Tensor) -> torch.Tensor:
        """Every image against every query: ``[B, D_img] x [Q, D_txt] -> [B, Q, D_img + D_txt]``."""
        b, q = image_features.shape[0], query_features.shape[0]
        return torch.cat([image_features[:, None, :].expand(b, q, -1), query_features.expand(b, q, -1)], dim=-1)

    # --- what callers use --------------------------------------------------------------------
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, V, 2]`` (index 1 = SUCCESS / true) for every vocabulary query."""
        return self.actor(self.pair_up(self.encode_images(images), self.encode_queries()))

    def logits_and_value(self, images: torch.Tensor, rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """RL_f: logits ``[B, V, 2]`` and V(s) ``[B]`` from one pass of the image encoder
        (``rows``: as in :meth:`encode_images`)."""
        features = self.encode_images(images, rows)
        return self.actor(self.pair_up(features, self.encode_queries())), self.critic(features).squeeze(-1)

    def pair_logits_and_value(self, images: torch.Tensor, query_ids: torch.Tensor,
                              rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """RL_b: logits ``[B, 2]`` and V(s, q) ``[B]`` for one query per image (per row of ``rows``,
        as in :meth:`encode_images`)."""
        features = self.encode_images(images, rows)
        queries = self.encode_queries(query_ids)
        joint = torch.cat([features, queries], dim=-1)
        critic_in = joint if self.config.critic == "image_query" else features
        return self.actor(joint), self.critic(critic_in).squeeze(-1)

    def logits_and_query_values(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """RL_b rollouts: logits ``[B, V, 2]`` and V(s, q) ``[B, V]`` for every query at once."""
        features = self.encode_images(images)
        joint = self.pair_up(features, self.encode_queries())
        critic_in = joint if self.config.critic == "image_query" else features[:, None, :].expand(*joint.shape[:2], -1)
        return self.actor(joint), self.critic(critic_in).squeeze(-1)

    def probs(self, images: torch.Tensor) -> torch.Tensor:
        """p(true) ``[B, V]``: the ConditionModel contract shared with the ONNX runtime."""
        return torch.softmax(self.forward(images).float(), dim=-1)[..., 1]


def parameter_count(model: nn.Module) -> int:
    """Every trained parameter, the critic's included (``report.json``'s ``parameter_count``)."""
    return sum(p.numel() for p in model.parameters())


def deployed_parameter_count(model: ConditionClassifier) -> int:
    """The parameters of what the exported model computes: everything but the critic, which only
    PPO uses (``cerl.parameter_count`` in the ONNX metadata and the model card's count)."""
    critic = {id(p) for p in model.critic.parameters()}
    return sum(p.numel() for p in model.parameters() if id(p) not in critic)
