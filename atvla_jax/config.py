"""What the model is (`Config`) and how it is computed (`Compute`): frozen dataclasses, static under jit.

`Config` is what a checkpoint must match: shapes, the variant, the training objective. `Compute` is how the
same model runs: dtype, the Euler loop's form, the action expert's attention and dense kernels. Any `Compute`
runs any checkpoint, and a run resumed with other compute options is the same run.

`get(name, **overrides)` returns `sim_small`, `sim` or `go1`. The ablation variant (paper Table 3) is the
single field `variant`; what it means (tactile format, how touch enters, dual-stream training) is read
from `VARIANTS` through the properties `tactile_format`, `tactile_mode`, `uses_gate` and `dual_stream`,
so `dataclasses.replace(cfg, variant="Ex5")` is always consistent. Variants of either record come from
`dataclasses.replace`.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from typing import NamedTuple

TACTILE_FORMATS = ("force6d", "marker2d", "vt_image")  # the one list (train and the tests read it from here)
DTYPES = ("float32", "bfloat16")
# The action expert's attention: "einsum" (ours, `attention.attend`; the only one that returns weights),
# "dot_product" (one `jax.nn.dot_product_attention` call, XLA's implementation), "cudnn" (the same call on
# cuDNN's fused kernel; GPU) or "pallas" (`kernels.attention`: one Pallas kernel, online softmax; serving).
EXPERT_ATTENTIONS = ("einsum", "dot_product", "cudnn", "pallas")
SLOW_ATTENTIONS = ("einsum", "dot_product", "cudnn")  # the slow stream's self-attention (`attention.attend_tokens`)
# The slow stream's transformer blocks' dense layers: "native" (the weights cast to `dtype`, dots in it), "fp8"
# (weights and activations as e4m3 with per-tensor power-of-two scales, a dot of the e4m3 operands: one FP8 GEMM on
# Hopper; `fp8`), "fp8_static" (the same, the LayerNorm-fed layers' activation scales made once from the norm's
# bound instead of a max |x| on every call) or "fp8_bounded" (all four dense layers' activation scales made once, from
# the bound the norms and weights put on each layer's input: no max |x| on any call).
SLOW_GEMMS = ("native", "fp8", "fp8_static", "fp8_bounded")
# The action expert's dense sub-layers: "jnp" (jnp ops, compiled by XLA) or "pallas" (`kernels.dense`:
# LayerNorm + adaLN modulation + matmul, and matmul + gated residual, one kernel each; serving only).
EXPERT_DENSES = ("jnp", "pallas")
# The action expert blocks' dense weights: "float" (the checkpoint's, cast to `dtype`) or "int8" (weight-only int8,
# symmetric per output channel, `quantize`: the dot reads the int8 values, the scale multiplies its output).
EXPERT_WEIGHTS = ("float", "int8")
# The SlowCache's layout: "token_major" (keys and values `[L, B, T, Hkv, Dh]`, `slow_cache.SlowCache`) or
# "head_major" (`slow_cache.HeadMajorCache`: keys `[L, B, Hkv, Dh, T]`, values `[L, B, Hkv, T, Dh]`, the layout the
# einsum attention reads, made once by the slow stream instead of by every fast-stream call; serving).
CACHE_LAYOUTS = ("token_major", "head_major")
VISION_STEMS = ("linear", "conv")
GRIP_DIMS = (6, 13)  # the grip entries of the 14-D state (per arm: x, y, z, rx, ry, rz, grip)
PROPRIO = {"full": None, "grip": GRIP_DIMS, "none": ()}  # state dims the state encoder reads (None = all)


class Variant(NamedTuple):
    """One row of the paper's Table 3."""

    tactile_mode: str  # "none": state token is always the query (vanilla VLA); "direct": tactile token
    # always the query; "gated": the tactile gate switches the query per sample; "vtla" / "rdp": a tactile
    # baseline of Table 1 (`BASELINES`), computed by its own module in atvla_jax.baselines
    tactile_format: str  # which `obs["tactile"][...]` the model reads (ignored for "none")
    dual_stream: bool  # train with fast inputs k > 0 frames after the slow inputs


VARIANTS = {
    "Ex0": Variant("none", "force6d", False),  # vanilla VLA, no touch
    "Ex1": Variant("direct", "force6d", False),
    "Ex2": Variant("gated", "force6d", False),  # gate + adaptive cross-attention, no dual stream
    "Ex3": Variant("gated", "force6d", True),  # ours
    "Ex4": Variant("direct", "marker2d", False),
    "Ex5": Variant("gated", "marker2d", True),
    "Ex6": Variant("direct", "vt_image", False),
    "Ex7": Variant("gated", "vt_image", True),
}

# The paper's two tactile baselines (Table 1), not rows of Table 3: their own modules (atvla_jax.baselines) on the
# same config fields; the row says which touch they read and whether they train dual-stream.
BASELINES = {
    "VTLA": Variant("vtla", "vt_image", False),  # visuo-tactile images as extra tokens of the slow stream
    "RDP": Variant("rdp", "marker2d", True),  # PCA'd markers condition a fast decoder on the slow latent
}
ROWS = {**VARIANTS, **BASELINES}


@dataclasses.dataclass(frozen=True, kw_only=True)
class Config:
    """What the AT-VLA policy is: everything a checkpoint's weights and training depend on (`Compute`: how it runs)."""

    name: str = "custom"
    variant: str = "Ex3"
    # observation layout (docs/interfaces.md)
    action_dim: int = 14
    state_dim: int = 14
    proprio: str = "full"  # which state dims the state encoder reads: "full" (all 14), "grip" (the two grip
    # dims only: the arm poses enter through the cameras alone) or "none" (a learned constant state token).
    # Fewer dims close the copycat shortcut: a demo's pose trajectory identifies the episode, so a policy
    # that reads the poses can fit its demos without looking (docs/results.md, "Policies that learn")
    aux_privileged: float = 0.0  # > 0: weight of the privileged probe's loss (`privileged_probe`: the slow
    # tokens must predict the target object's pose, batch["aux_privileged"]); training only
    aux_privileged_dim: int = 8  # size of that target (envs_mjx.task.PRIVILEGED_DIM)
    privileged_dim: int = 0  # > 0: the fast stream also reads obs["privileged"] [B, privileged_dim] (the
    # target object's pose from the simulator; a diagnostic input, never available on a robot), concatenated to
    # the state before the state encoder
    n_cameras: int = 3
    image_size: int = 32  # H = W of every camera
    n_pads: int = 4
    n_markers: int = 63
    vt_image_size: int = 16  # h = w of each visuo-tactile image
    vocab_size: int = 512
    max_text_tokens: int = 16  # instruction length L may be <= this
    # vision tower (per camera, shared weights): patch embedding + optional ViT + projector to slow width
    patch_size: int = 8
    image_norm: str = "pm1"  # pixel scaling before the stem: "pm1" (x * 2 - 1) or "standard" ((x - mean) / std
    # per channel, `vision_encoder.SIM_IMAGE_MEAN/STD`, measured on the sim's renders): a dark scene in "pm1"
    # is a large constant offset with the objects a small perturbation on it
    vision_stem: str = "linear"  # "linear": one dense map per p x p patch (ViT); "conv": `conv_stem`, a few 3x3
    # convolutions down to the same token grid
    stem_channels: int = 32  # first conv's channels of the conv stem (doubling at every stride-2 conv)
    keypoints: int = 0  # > 0: K spatial-softmax keypoints per camera (`spatial_softmax`: where K learned features
    # are in the full-resolution image, sub-pixel), embedded and added to that camera's tokens; 0 = none
    keypoint_channels: int = 32  # channels of the keypoints' full-resolution 3x3 conv
    vit_layers: int = 0
    vit_width: int = 128
    vit_heads: int = 4
    vit_mlp_ratio: float = 4.0
    # slow-stream backbone (bidirectional over [image tokens, text tokens])
    slow_layers: int = 2
    slow_width: int = 128
    slow_heads: int = 4
    slow_kv_heads: int = 4
    slow_head_dim: int = 32
    mlp_ratio: float = 4.0  # backbone (GELU MLP; 6.0 matches the params and FLOPs of a 4x SwiGLU)
    # action expert (DiT over [condition token, H noisy action tokens])
    chunk: int = 16  # H
    expert_layers: int = 4
    expert_width: int = 128
    expert_heads: int = 2  # few wide heads and one KV head: at batch 1 on CPU each head is a separate tiny matmul
    expert_kv_heads: int = 1
    expert_head_dim: int = 64
    expert_mlp_ratio: float = 2.0
    time_embed_dim: int = 64
    # tactile encoder / gate
    tactile_hidden: int = 128
    vt_patch: int = 4  # patch size of the vt_image encoder
    gate_hidden: int = 64
    gate_threshold: float = 0.5
    keep_state_in_contact: bool = False  # False = the paper: the tactile token replaces the state token;
    # True: the active query is tactile token + state token (keeps proprioception during contact)
    train_switch: str = "label"  # what switches the query in `loss` for gated variants: "label" (teacher
    # forcing with the contact label) or "gate" (the gate's own decision, as at inference)
    # flow matching
    flow_steps: int = 5
    time_beta_a: float = 1.5
    time_beta_b: float = 1.0
    gate_loss_weight: float = 0.01  # lambda_1
    # initialisation
    adaln_zero: bool = True  # zero-init the adaLN gates (DiT adaLN-Zero); tests turn it off for random nets
    cross_gate_open: bool = False  # init the cross-attention gate of every DiT block at 1 instead of 0: the
    # slow tokens (images, language) enter the expert only through that branch, so a zero gate gives the whole
    # slow stream zero gradient at init (PixArt-alpha leaves its cross-attention ungated for this reason)

    def __post_init__(self):
        _check_field_types(self)
        if self.variant not in ROWS:
            raise ValueError(f"variant={self.variant!r}: expected one of {sorted(ROWS)}")
        if self.image_norm not in ("pm1", "standard"):
            raise ValueError(f"image_norm={self.image_norm!r}: expected 'pm1' or 'standard'")
        if self.vision_stem not in VISION_STEMS:
            raise ValueError(f"vision_stem={self.vision_stem!r}: expected one of {VISION_STEMS}")
        if self.vision_stem == "conv" and self.patch_size & (self.patch_size - 1):
            raise ValueError(f"vision_stem='conv' needs a power-of-2 patch_size, got {self.patch_size}")
        if self.proprio not in PROPRIO:
            raise ValueError(f"proprio={self.proprio!r}: expected one of {tuple(PROPRIO)}")
        if self.aux_privileged < 0:
            raise ValueError(f"aux_privileged={self.aux_privileged} must be >= 0")
        if self.privileged_dim < 0:
            raise ValueError(f"privileged_dim={self.privileged_dim} must be >= 0")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size={self.image_size} is not a multiple of patch_size={self.patch_size}")
        if self.vt_image_size % self.vt_patch:
            raise ValueError(f"vt_image_size={self.vt_image_size} is not a multiple of vt_patch={self.vt_patch}")
        for heads, kv, what in ((self.slow_heads, self.slow_kv_heads, "slow"),
                                (self.expert_heads, self.expert_kv_heads, "expert")):
            if heads % kv:
                raise ValueError(f"{what}_heads={heads} is not a multiple of {what}_kv_heads={kv}")
        if self.train_switch not in ("label", "gate"):
            raise ValueError(f"train_switch={self.train_switch!r}: expected 'label' or 'gate'")
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps={self.flow_steps} must be >= 1")
        if self.time_embed_dim % 2:
            raise ValueError(f"time_embed_dim={self.time_embed_dim}: expected an even number (sin and cos halves)")
        if self.proprio == "grip" and max(GRIP_DIMS) >= self.state_dim:
            raise ValueError(f"proprio='grip' reads state dims {GRIP_DIMS}: state_dim={self.state_dim} must be > "
                             f"{max(GRIP_DIMS)}")
        if not 0.0 < self.gate_threshold < 1.0:
            raise ValueError(f"gate_threshold={self.gate_threshold}: expected a probability in (0, 1)")

    # --- what the variant means (paper Table 3) ---
    @property
    def tactile_mode(self) -> str:
        return ROWS[self.variant].tactile_mode

    @property
    def tactile_format(self) -> str:
        return ROWS[self.variant].tactile_format

    @property
    def uses_touch(self) -> bool:
        return self.tactile_mode != "none"

    @property
    def is_baseline(self) -> bool:
        """Whether the variant is one of Table 1's tactile baselines (`BASELINES`), not AT-VLA."""
        return self.variant in BASELINES

    @property
    def uses_gate(self) -> bool:
        return self.tactile_mode == "gated"

    @property
    def dual_stream(self) -> bool:
        """Whether training samples the fast inputs k > 0 frames after the slow ones (train's job)."""
        return ROWS[self.variant].dual_stream

    @property
    def reads_privileged(self) -> bool:
        """Whether training needs the demos' `privileged` field (as an input or as the probe's target)."""
        return self.privileged_dim > 0 or self.aux_privileged > 0

    # --- derived sizes ---
    @property
    def tokens_per_camera(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def n_image_tokens(self) -> int:
        return self.n_cameras * self.tokens_per_camera

    @property
    def n_slow_tokens(self) -> int:
        """T of the SlowCache for a full-length instruction."""
        return self.n_image_tokens + self.max_text_tokens

    def tactile_shape(self, fmt: str | None = None) -> tuple[int, ...]:
        """Per-sample shape of `obs["tactile"][fmt]` (default: the variant's `tactile_format`)."""
        return {
            "force6d": (self.n_pads, 6),
            "marker2d": (self.n_pads, self.n_markers, 2),
            "vt_image": (self.n_pads, self.vt_image_size, self.vt_image_size, 3),
        }[fmt or self.tactile_format]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Compute:
    """How the policy is computed: options no weight depends on, so any set runs (and resumes) any checkpoint."""

    dtype: str = "float32"  # compute dtype; softmax, norms, the gate and the sampled actions stay f32
    unroll_steps: bool = False  # the Euler loop as straight-line code instead of one fori_loop
    expert_attention: str = "einsum"  # the action expert's attention: one of EXPERT_ATTENTIONS
    expert_dense: str = "jnp"  # the action expert's dense sub-layers: one of EXPERT_DENSES
    # Serving options (issue 16). `fuse_expert`, `expert_weights` and `slow_gemm` read params in their own form, which
    # `serving_params.serving_params` makes from a checkpoint's params once, at serve time (checkpoints never hold it).
    euler_steps: int = 0  # Euler steps of the sampler; 0 = the model config's `flow_steps` (what it trained with)
    fuse_expert: bool = False  # the expert's fused form: every layer's adaLN modulation of every Euler step added
    # once per call (one op, not one per layer-step) and LayerNorm + modulation as one f32 expression (one pass of
    # statistics, one cast) feeding each matmul (`dit_block.FUSED_DENSE`)
    expert_weights: str = "float"  # the expert blocks' dense weights: one of EXPERT_WEIGHTS
    cache_layout: str = "token_major"  # the SlowCache's layout: one of CACHE_LAYOUTS
    slow_attention: str = "einsum"  # the slow stream's self-attention (vision tower and backbone): SLOW_ATTENTIONS;
    # "cudnn" is the fused (flash) kernel on the GPU, no [T, T] logits in memory (issue 16)
    slow_gemm: str = "native"  # the slow stream's blocks' dense layers: one of SLOW_GEMMS; the "fp8" ones read its
    # params in their FP8 forms (`serving_params`)

    def __post_init__(self):
        _check_field_types(self)
        for name, allowed in (("dtype", DTYPES), ("expert_attention", EXPERT_ATTENTIONS),
                              ("expert_dense", EXPERT_DENSES), ("expert_weights", EXPERT_WEIGHTS),
                              ("cache_layout", CACHE_LAYOUTS), ("slow_attention", SLOW_ATTENTIONS),
                              ("slow_gemm", SLOW_GEMMS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r}: expected one of {allowed}")
        if self.cache_layout == "head_major" and self.expert_attention != "einsum":
            raise ValueError(f"cache_layout='head_major' is the einsum attention's layout: expert_attention="
                             f"{self.expert_attention!r} reads the token-major cache")
        if self.expert_dense == "pallas" and (self.fuse_expert or self.expert_weights != "float"):
            raise ValueError("expert_dense='pallas' reads the float, unfused expert: fuse_expert and "
                             "expert_weights='int8' are jnp-path options")

    @property
    def transforms_params(self) -> bool:
        """Whether this compute reads params in a serving form (`serving_params.serving_params` makes it)."""
        return self.fuse_expert or self.expert_weights != "float" or self.slow_gemm != "native"

    @property
    def uses_pallas(self) -> bool:
        """Whether a Pallas kernel runs (the expert's tokens are then padded to Triton's blocks)."""
        return "pallas" in (self.expert_attention, self.expert_dense)


# Compute options as the model config held them before `Compute` existed (checkpoints and serve_bench flags of
# then): old field -> (Compute field, old value -> new value). "xla" named two different things.
LEGACY_COMPUTE = {
    "dtype": ("dtype", {}),
    "unroll_steps": ("unroll_steps", {}),
    "attention_impl": ("expert_attention", {"xla": "dot_product"}),
    "expert_kernels": ("expert_dense", {"xla": "jnp"}),
}


def legacy_compute_value(old_field: str, value):
    """`value` of a pre-`Compute` option (`attention_impl="xla"`) as the `Compute` field's (`"dot_product"`)."""
    return LEGACY_COMPUTE[old_field][1].get(value, value)


def split_legacy(fields: dict) -> tuple[dict, Compute]:
    """A model config as a dict, possibly from before `Compute` (the compute options among the model's fields)
    -> (the model's fields, the `Compute` those options name; the default where there are none)."""
    model = {k: v for k, v in fields.items() if k not in LEGACY_COMPUTE}
    compute = {LEGACY_COMPUTE[k][0]: legacy_compute_value(k, v) for k, v in fields.items() if k in LEGACY_COMPUTE}
    return model, Compute(**compute)


# Ranges of the numeric fields (every other int field is a size: >= 1). Checked on every construction, so a
# config from `--set`, `dataclasses.replace` or a checkpoint's JSON never reaches the model with a size of 0.
_AT_LEAST_ZERO = {"Config": ("privileged_dim", "vit_layers", "slow_layers", "keypoints"), "Compute": ("euler_steps",)}
_POSITIVE_FLOATS = ("vit_mlp_ratio", "mlp_ratio", "expert_mlp_ratio", "time_beta_a", "time_beta_b")
_NONNEGATIVE_FLOATS = ("aux_privileged", "gate_loss_weight")


def _check_field_types(cfg: Config | Compute) -> None:
    """Type and range of every int / float / bool field, naming the field, the value and what is allowed."""
    for f in dataclasses.fields(cfg):
        value, kind = getattr(cfg, f.name), str(f.type)
        if kind == "bool" and not isinstance(value, bool):
            raise ValueError(f"{f.name}={value!r}: expected True or False")
        if kind == "int":
            low = 0 if f.name in _AT_LEAST_ZERO[type(cfg).__name__] else 1
            if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < low:
                raise ValueError(f"{f.name}={value!r}: expected an integer >= {low}")
        if kind == "float":
            low, allowed = (0.0, "a finite number > 0") if f.name in _POSITIVE_FLOATS else (
                (0.0, "a finite number >= 0") if f.name in _NONNEGATIVE_FLOATS else (-math.inf, "a finite number"))
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
            if not ok or value < low or (value == low and f.name in _POSITIVE_FLOATS):
                raise ValueError(f"{f.name}={value!r}: expected {allowed}")


COMPUTE = Compute()  # the default: f32, one fori_loop, einsum attention, jnp dense layers, the config's flow
# steps, the checkpoint's params as they are

CONFIGS = {
    # trains on 2 CPU cores in minutes; fast stream sized for <= 10 ms at batch 1 on 2 CPU cores
    "sim_small": Config(name="sim_small"),
    # default GPU training config
    "sim": Config(
        name="sim", patch_size=4, slow_layers=6, slow_width=384, slow_heads=6, slow_kv_heads=6,
        slow_head_dim=64, expert_layers=6, expert_width=384, expert_heads=6, expert_kv_heads=2,
        expert_head_dim=64, expert_mlp_ratio=4.0, time_embed_dim=128, tactile_hidden=256, gate_hidden=128,
    ),
    # GO-1-sized random weights for latency only: InternViT-300M-like tower (448 px, 256 tokens per camera:
    # patch 28 stands in for patch 14 + 2x2 pixel shuffle), InternLM2-1.8B-like 24 x 2048 backbone,
    # action expert 24 x 1024, 16 heads / 8 KV heads, head dim 64, chunk 30, 5 flow steps.
    "go1": Config(
        name="go1", image_size=448, patch_size=28, vit_layers=24, vit_width=1024, vit_heads=16,
        vocab_size=92544, max_text_tokens=32, slow_layers=24, slow_width=2048, slow_heads=16, mlp_ratio=6.0,
        slow_kv_heads=8, slow_head_dim=128, chunk=30, expert_layers=24, expert_width=1024,
        expert_heads=16, expert_kv_heads=8, expert_head_dim=64, expert_mlp_ratio=4.0, time_embed_dim=256,
        tactile_hidden=512, gate_hidden=256,
    ),
}


def get(name: str, **overrides) -> Config:
    """The named config (`sim_small`, `sim`, `go1`), with field overrides (e.g. `variant="Ex5"`)."""
    if name not in CONFIGS:
        raise ValueError(f"config {name!r}: expected one of {sorted(CONFIGS)}")
    computed = sorted(set(overrides) & (set(LEGACY_COMPUTE) | {f.name for f in dataclasses.fields(Compute)}))
    if computed:
        raise ValueError(f"{computed}: how the model is computed, not what it is: pass config.Compute(...) "
                         "to the policy's functions instead")
    return dataclasses.replace(CONFIGS[name], **overrides)
