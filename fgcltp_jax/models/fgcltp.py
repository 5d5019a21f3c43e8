"""The FG-CLTP model: tactile point, tactile image and text towers projected into one space.

Variants (one config field, ``ModelConfig.variant``; ``VARIANT_SPECS`` is the one table of them). The
paper's three rows and image2d, then the cells that complete the captions x regression factorial, then
two controls:

========================  ==================  =====================  ==========  ===================
variant                   captions            towers aligned          regression  paper
========================  ==================  =====================  ==========  ===================
``fgcltp``                numeric tokens      points, image, text     yes         FG-CLTP
``fgcltp_notoken``        plain numbers       points, image, text     yes         "w/o token" ablation
``cltp``                  qualitative words   points, image, text     no          CLTP baseline
``image2d``               qualitative words   image, text             no          TVL / UniTouch / AnyTouch
``fgcltp_noreg``          numeric tokens      points, image, text     no          (factorial cell)
``fgcltp_notoken_noreg``  plain numbers       points, image, text     no          (factorial cell)
``cltp_reg``              qualitative words   points, image, text     yes         (factorial cell)
``touch_image``           none                points, image           no          (control: no language)
``random_init``           none                (untrained)             no          (control: the floor)
========================  ==================  =====================  ==========  ===================

"w/o token" reads two ways (plain numbers in place of tokens, with or without the regression loss);
the factorial holds both. ``touch_image`` aligns the point and image towers only: what language adds
at all. ``random_init`` is the point tower at its random initialisation, never trained (the run takes
no step): what training adds at all.

The regression head reads the tactile feature of the point tower (of the image tower for
``image2d``, which has no point tower). One learnable ``logit_scale`` starts at log(1/0.07).
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from fgcltp_jax.models.heads import ProjectionHead, RegressionHead
from fgcltp_jax.models.image_encoder import IMAGE_PRESETS, ImageEncoder
from fgcltp_jax.models.point_encoder import POINT_PRESETS, PointEncoder
from fgcltp_jax.models.text_clip import CLIPTextConfig, CLIPTextTransformer, vit_b_32_text
from fgcltp_jax.models.text_minilm import MiniLMConfig, MiniLMEncoder
from fgcltp_jax.models.transformer import check_attention, check_gelu

LOGIT_SCALE_INIT = math.log(1.0 / 0.07)
"""CLIP's initial temperature, as open_clip: the logit scale is a parameter of the model."""



@dataclasses.dataclass(frozen=True)
class VariantSpec:
    captions: str | None
    """The caption style of its text loss (``data.language.STYLES``); None: no text loss."""
    regression: bool
    tactile: bool = True
    """Whether it has the point tower (image2d reads the tactile image alone)."""
    trained: bool = True


VARIANT_SPECS = {
    "fgcltp": VariantSpec("tokens", True),
    "fgcltp_notoken": VariantSpec("numbers", True),
    "cltp": VariantSpec("words", False),
    "image2d": VariantSpec("words", False, tactile=False),
    "fgcltp_noreg": VariantSpec("tokens", False),
    "fgcltp_notoken_noreg": VariantSpec("numbers", False),
    "cltp_reg": VariantSpec("words", True),
    "touch_image": VariantSpec(None, False),
    "random_init": VariantSpec(None, False, trained=False),
}
VARIANTS = tuple(VARIANT_SPECS)
PAPER_VARIANTS = ("fgcltp", "fgcltp_notoken", "cltp", "image2d")
"""The paper's rows (Fig. 5, Tables II and III) and image2d: the study's default."""
FACTORIAL = {(spec.captions, spec.regression): name for name, spec in VARIANT_SPECS.items()
             if spec.trained and spec.tactile and spec.captions}
"""``{(caption style, regression): variant}``: the 3 x 2 captions x regression factorial."""
TEXT_TOWERS = ("minilm", "clip")
# The CLIP tower reads the project's tokenizer (MiniLM WordPiece ids, numeric tokens after them); with
# an attention mask it pools at the last attended position, the [SEP].
CLIP_ON_PROJECT_TOKENIZER = vit_b_32_text(vocab_size=MiniLMConfig().vocab_size, eos_token_id=102, projection_dim=None)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    variant: str = "fgcltp"
    point_preset: str = "tiny"
    image_preset: str = "tiny"
    image_size: tuple[int, int] = (128, 128)
    displacement_channels: bool = True
    """Feed the point tower the displacement (mm / 10) beside the unified xyz: in the unified cloud the
    in-plane marker motion is only 0.01-0.1 units, too small for the tower to see slide and twist
    (probe figures in docs/results.md)."""
    embed_dim: int = 256
    text: MiniLMConfig = MiniLMConfig()
    text_tower: str = "minilm"
    """``minilm`` (all-MiniLM-L6-v2, pretrained offline) or ``clip`` (the paper's CLIP text transformer,
    shaped by ``clip``; no CLIP weights ship offline, so it starts from random init)."""
    clip: CLIPTextConfig = CLIP_ON_PROJECT_TOKENIZER
    bf16: bool = False
    """Compute the towers in bfloat16 (parameters, losses and the optimizer stay float32)."""
    gelu: str = "erf"
    """The point and image towers' GELU: ``erf`` (exact, as PointBERT and ViT) or ``tanh``."""
    attention: str = "xla"
    """The point and image towers' attention kernel: ``xla`` (any device), ``cudnn`` (cuDNN's fused
    kernel: GPU and ``bf16`` only) or ``auto`` (cuDNN's on a GPU with ``bf16``, else XLA's; the same
    parameters, so a run trained with it restores on any device)."""
    num_targets: int = 8
    """Outputs of the regression head (angles as sin, cos pairs): the training loop checks it against
    ``data.targets``."""
    logit_scale_init: float = LOGIT_SCALE_INIT

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose from {VARIANTS}")
        if self.point_preset not in POINT_PRESETS:
            raise ValueError(f"unknown point preset {self.point_preset!r}; choose from {sorted(POINT_PRESETS)}")
        check_gelu(self.gelu)
        check_attention(self.attention)
        if self.attention == "cudnn" and not self.bf16:
            raise ValueError("attention 'cudnn' needs bf16 (cuDNN's fused kernel takes half precision only)")
        if self.text_tower not in TEXT_TOWERS:
            raise ValueError(f"unknown text tower {self.text_tower!r}; choose from {TEXT_TOWERS}")
        if self.image_preset not in IMAGE_PRESETS:
            raise ValueError(f"unknown image preset {self.image_preset!r}; choose from {sorted(IMAGE_PRESETS)}")

    @property
    def spec(self) -> VariantSpec:
        return VARIANT_SPECS[self.variant]

    @property
    def caption_style(self) -> str:
        """The captions its loader builds (the words of a variant without a text loss: its evaluators'
        prompts, never a training signal)."""
        return self.spec.captions or "words"

    @property
    def regression(self) -> bool:
        return self.spec.regression

    @property
    def trained(self) -> bool:
        return self.spec.trained

    @property
    def modalities(self) -> tuple[str, ...]:
        """The towers its loss aligns (``random_init``: those it would, untrained)."""
        towers = ("tactile", "image") if self.spec.tactile else ("image",)
        return towers + ("text",) if self.spec.captions is not None or not self.spec.trained else towers


class FGCLTP(nn.Module):
    config: ModelConfig

    def setup(self):
        c = self.config
        dtype = jnp.bfloat16 if c.bf16 else jnp.float32
        if "tactile" in c.modalities:
            point = dataclasses.replace(POINT_PRESETS[c.point_preset], in_channels=6 if c.displacement_channels else 3, dtype=dtype, gelu=c.gelu, attention=c.attention)
            self.point = PointEncoder(point)
            self.proj_tactile = ProjectionHead(c.embed_dim)
        image = dataclasses.replace(IMAGE_PRESETS[c.image_preset], image_size=tuple(c.image_size), dtype=dtype, gelu=c.gelu, attention=c.attention)
        self.image = ImageEncoder(image)
        self.proj_image = ProjectionHead(c.embed_dim)
        if c.text_tower == "clip":
            self.text = CLIPTextTransformer(c.clip, dtype=dtype)
        else:
            self.text = MiniLMEncoder(c.text, normalize=False, dtype=dtype)
        self.proj_text = ProjectionHead(c.embed_dim)
        if c.regression:
            self.regression_head = RegressionHead(c.num_targets)
        self.logit_scale = self.param("logit_scale", lambda _: jnp.asarray(c.logit_scale_init, jnp.float32))

    def __call__(self, batch: dict, *, text: bool = True) -> dict:
        """The towers' embeddings, the pooled tactile features and the regression head's output.
        ``text=False`` leaves the text tower out (its projection is initialised on zeros): an init
        whose text tower is loaded pretrained, every other parameter as a full init gives it (a
        parameter's value depends on its path alone), without compiling the tower's init."""
        c = self.config
        out = {"logit_scale": self.logit_scale}
        image_feature = self.image(batch["image"]).astype(jnp.float32)
        out["image"] = self.proj_image(image_feature)
        if "text" in c.modalities and text:
            out["text"] = self.embed_text(batch["input_ids"], batch["attention_mask"])
        elif "text" in c.modalities:
            if c.text_tower != "minilm":
                raise ValueError(f"text=False initialises the projection of the MiniLM tower only, not {c.text_tower!r}")
            self.proj_text(jnp.zeros((1, c.text.hidden_size), jnp.float32))
        tactile_feature = image_feature
        if "tactile" in c.modalities:
            tactile_feature = self.point(batch["points"]).astype(jnp.float32)
            out["tactile"] = self.proj_tactile(tactile_feature)
        if c.regression:
            out["regression"] = self.regression_head(tactile_feature)
        out["features"] = tactile_feature
        return out

    def encode(self, batch: dict) -> jax.Array:
        """The frozen tactile feature used by the evaluation probes (point tower; image for image2d)."""
        if "tactile" in self.config.modalities:
            return self.point(batch["points"]).astype(jnp.float32)
        return self.image(batch["image"]).astype(jnp.float32)

    def embed_text(self, input_ids: jax.Array, attention_mask: jax.Array) -> jax.Array:
        feature = self.text(input_ids, attention_mask)
        if self.config.text_tower == "clip":
            feature = feature.pooler_output if feature.text_embeds is None else feature.text_embeds
        return self.proj_text(feature.astype(jnp.float32))

