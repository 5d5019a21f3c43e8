"""Pretrained CLIP text-tower weights (Hugging Face or open_clip / OpenAI) -> ``text_clip`` params.

Both naming schemes are accepted, detected from the key that ends in ``token_embedding.weight``:

* Hugging Face (``CLIPModel``, ``CLIPTextModel``, ``CLIPTextModelWithProjection``): ``[text_model.]
  embeddings.token_embedding.weight``, ``embeddings.position_embedding.weight``,
  ``encoder.layers.{i}.self_attn.{q,k,v,out}_proj.{weight,bias}``, ``layer_norm{1,2}``,
  ``mlp.fc{1,2}``, ``final_layer_norm``, and ``text_projection.weight`` (Linear, (proj, width)) next to
  ``text_model.``. Recent ``transformers`` save ``CLIPTextModel`` without the ``text_model.`` prefix.
* open_clip / OpenAI: ``[text.]token_embedding.weight``, ``positional_embedding``,
  ``transformer.resblocks.{i}.attn.in_proj_{weight,bias}`` (q, k, v stacked), ``attn.out_proj``,
  ``ln_1``, ``ln_2``, ``mlp.c_fc``, ``mlp.c_proj``, ``ln_final``, ``text_projection`` (a (width, proj)
  matrix used as ``x @ P``, so NOT transposed).

A leading ``module.`` (DDP) is stripped. Vision keys (``visual.*``, ``vision_model.*``,
``visual_projection*``), ``logit_scale``/``logit_bias``, ``position_ids``, ``attn_mask`` and the OpenAI
scalars are ignored; any other unused key is an error (``strict=True``), as are missing keys and
shape mismatches, all listed in one ValueError.

The numeric-token rows (``token_embedding/numeric``) have no pretrained counterpart; they start from
``numeric_init`` (default normal(0.02)), and :func:`init_numeric_from_words` can set each row to the
mean embedding of its plain-words reading.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence

import jax
import numpy as np

from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.models.numeric_embedding import BASE, NUMERIC
from fgcltp_jax.models.text_clip import CLIPTextConfig

HF = "hf"
OPENAI = "openai"

_IGNORED = re.compile(
    r"^(visual\.|vision_model\.|visual_projection|logit_scale|logit_bias|input_resolution$|context_length$|"
    r"vocab_size$|attn_mask$|text\.attn_mask$|(.*\.)?position_ids$)"
)


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu()
        if not x.dtype.is_floating_point:
            return x.numpy()
        return x.float().numpy()
    return np.asarray(x)


def _strip_module(state_dict: Mapping) -> dict:
    keys = list(state_dict)
    if keys and all(k.startswith("module.") for k in keys):
        return {k[len("module."):]: v for k, v in state_dict.items()}
    return dict(state_dict)


def detect_scheme(state_dict: Mapping) -> tuple[str, str, str]:
    """(scheme, text prefix, root prefix) of a CLIP state dict; ValueError if no text tower is found."""
    hits = [k for k in state_dict if k.endswith("token_embedding.weight")]
    if len(hits) != 1:
        raise ValueError(
            "cannot find the CLIP text tower: expected exactly one key ending in 'token_embedding.weight' "
            f"(HF 'text_model.embeddings.token_embedding.weight' or open_clip 'token_embedding.weight'), found {hits}"
        )
    key = hits[0]
    if key.endswith("embeddings.token_embedding.weight"):
        prefix = key[: -len("embeddings.token_embedding.weight")]
        root = prefix[: -len("text_model.")] if prefix.endswith("text_model.") else prefix
        return HF, prefix, root
    prefix = key[: -len("token_embedding.weight")]
    return OPENAI, prefix, prefix


def _layer_count(state_dict: Mapping, scheme: str, prefix: str) -> int:
    pat = (
        re.compile(re.escape(prefix) + r"encoder\.layers\.(\d+)\.")
        if scheme == HF
        else re.compile(re.escape(prefix) + r"transformer\.resblocks\.(\d+)\.")
    )
    idx = {int(m.group(1)) for k in state_dict if (m := pat.match(k))}
    return max(idx) + 1 if idx else 0


def infer_clip_text_config(state_dict: Mapping, **overrides) -> CLIPTextConfig:
    """A ``CLIPTextConfig`` from weight shapes: vocab, width, layers, heads (= width // 64), context
    length, MLP width, projection dim (None without one). ``eos_token_id`` defaults to ``vocab - 1``
    (OpenAI's EOT is the last id); ``hidden_act`` (not visible in shapes) defaults to quick_gelu, the
    OpenAI choice; pass ``hidden_act="gelu"`` for most LAION open_clip models. ``overrides`` win.
    """
    sd = _strip_module(state_dict)
    scheme, prefix, root = detect_scheme(sd)
    vocab, width = _np(sd[prefix + "embeddings.token_embedding.weight" if scheme == HF else prefix + "token_embedding.weight"]).shape
    if scheme == HF:
        ctx = _np(sd[prefix + "embeddings.position_embedding.weight"]).shape[0]
        fc1 = sd.get(prefix + "encoder.layers.0.mlp.fc1.weight")
        inter = _np(fc1).shape[0] if fc1 is not None else 4 * width
        proj = sd.get(root + "text_projection.weight")
        proj_dim = _np(proj).shape[0] if proj is not None else None
    else:
        ctx = _np(sd[prefix + "positional_embedding"]).shape[0]
        fc1 = sd.get(prefix + "transformer.resblocks.0.mlp.c_fc.weight")
        inter = _np(fc1).shape[0] if fc1 is not None else 4 * width
        proj = sd.get(prefix + "text_projection")
        if proj is not None:
            proj_dim = _np(proj).shape[1]
        elif (lin := sd.get(prefix + "text_projection.weight")) is not None:
            proj_dim = _np(lin).shape[0]
        else:
            proj_dim = None
    fields = dict(
        vocab_size=int(vocab),
        hidden_size=int(width),
        num_layers=_layer_count(sd, scheme, prefix),
        num_heads=max(1, int(width) // 64),
        intermediate_size=int(inter),
        max_position=int(ctx),
        eos_token_id=int(vocab) - 1,
        projection_dim=None if proj_dim is None else int(proj_dim),
    )
    fields.update(overrides)
    return CLIPTextConfig(**fields)


def _key_map(config: CLIPTextConfig, scheme: str, prefix: str, root: str, sd: Mapping):
    """[(source key, param path, transform, expected source shape)] for every pretrained tensor.

    ``transform`` is applied to the float32 source array. The OpenAI in-projection is handled by
    slicing: entries ``(key, path, ("slice", j), shape)`` take the j-th third of ``key``.
    """
    w, inter, ctx, v = config.hidden_size, config.intermediate_size, config.max_position, config.vocab_size
    T = "T"  # transpose (torch Linear (out, in) -> Dense kernel (in, out))
    I = "I"  # noqa: E741  identity
    out = []
    if scheme == HF:
        p = prefix
        out += [
            (p + "embeddings.token_embedding.weight", ("token_embedding", BASE), I, (v, w)),
            (p + "embeddings.position_embedding.weight", ("position_embedding",), I, (ctx, w)),
        ]
        for i in range(config.num_layers):
            lp, dst = f"{p}encoder.layers.{i}.", f"layers_{i}"
            for ln in ("layer_norm1", "layer_norm2"):
                out += [
                    (lp + f"{ln}.weight", (dst, ln, "scale"), I, (w,)),
                    (lp + f"{ln}.bias", (dst, ln, "bias"), I, (w,)),
                ]
            for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
                out += [
                    (lp + f"self_attn.{proj}.weight", (dst, "self_attn", proj, "kernel"), T, (w, w)),
                    (lp + f"self_attn.{proj}.bias", (dst, "self_attn", proj, "bias"), I, (w,)),
                ]
            out += [
                (lp + "mlp.fc1.weight", (dst, "mlp", "fc1", "kernel"), T, (inter, w)),
                (lp + "mlp.fc1.bias", (dst, "mlp", "fc1", "bias"), I, (inter,)),
                (lp + "mlp.fc2.weight", (dst, "mlp", "fc2", "kernel"), T, (w, inter)),
                (lp + "mlp.fc2.bias", (dst, "mlp", "fc2", "bias"), I, (w,)),
            ]
        out += [
            (p + "final_layer_norm.weight", ("final_layer_norm", "scale"), I, (w,)),
            (p + "final_layer_norm.bias", ("final_layer_norm", "bias"), I, (w,)),
        ]
        if config.projection_dim is not None:
            out.append((root + "text_projection.weight", ("text_projection", "kernel"), T, (config.projection_dim, w)))
        return out

    p = prefix
    out += [
        (p + "token_embedding.weight", ("token_embedding", BASE), I, (v, w)),
        (p + "positional_embedding", ("position_embedding",), I, (ctx, w)),
    ]
    for i in range(config.num_layers):
        lp, dst = f"{p}transformer.resblocks.{i}.", f"layers_{i}"
        for src, ln in (("ln_1", "layer_norm1"), ("ln_2", "layer_norm2")):
            out += [
                (lp + f"{src}.weight", (dst, ln, "scale"), I, (w,)),
                (lp + f"{src}.bias", (dst, ln, "bias"), I, (w,)),
            ]
        for j, proj in enumerate(("q_proj", "k_proj", "v_proj")):
            out += [
                (lp + "attn.in_proj_weight", (dst, "self_attn", proj, "kernel"), ("slice_T", j), (3 * w, w)),
                (lp + "attn.in_proj_bias", (dst, "self_attn", proj, "bias"), ("slice", j), (3 * w,)),
            ]
        out += [
            (lp + "attn.out_proj.weight", (dst, "self_attn", "out_proj", "kernel"), T, (w, w)),
            (lp + "attn.out_proj.bias", (dst, "self_attn", "out_proj", "bias"), I, (w,)),
            (lp + "mlp.c_fc.weight", (dst, "mlp", "fc1", "kernel"), T, (inter, w)),
            (lp + "mlp.c_fc.bias", (dst, "mlp", "fc1", "bias"), I, (inter,)),
            (lp + "mlp.c_proj.weight", (dst, "mlp", "fc2", "kernel"), T, (w, inter)),
            (lp + "mlp.c_proj.bias", (dst, "mlp", "fc2", "bias"), I, (w,)),
        ]
    out += [
        (p + "ln_final.weight", ("final_layer_norm", "scale"), I, (w,)),
        (p + "ln_final.bias", ("final_layer_norm", "bias"), I, (w,)),
    ]
    if config.projection_dim is not None:
        if p + "text_projection" not in sd and p + "text_projection.weight" in sd:  # open_clip proj_type="linear"
            out.append((p + "text_projection.weight", ("text_projection", "kernel"), T, (config.projection_dim, w)))
        else:
            out.append((p + "text_projection", ("text_projection", "kernel"), I, (w, config.projection_dim)))
    return out


def _set(tree: dict, path: Sequence[str], value) -> None:
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def convert_clip_text_state_dict(
    state_dict: Mapping[str, np.ndarray],
    config: CLIPTextConfig | None = None,
    *,
    numeric_init: Callable | None = None,
    rng: jax.Array | int = 0,
    strict: bool = True,
) -> dict:
    """The ``params`` collection of ``CLIPTextTransformer(config)`` from an HF or open_clip state dict.

    Arrays may be numpy or torch tensors; all come back as float32 numpy arrays. ``config`` defaults
    to :func:`infer_clip_text_config`. With ``projection_dim=None`` any projection in the checkpoint is
    ignored. ``numeric_init(key, shape, dtype)`` (a flax initializer; default normal(0.02)) fills the
    numeric-token rows, drawn with ``rng``. Raises ValueError listing missing keys, shape mismatches
    and (``strict``) unused non-vision keys.
    """
    sd = _strip_module(state_dict)
    if config is None:
        config = infer_clip_text_config(sd)
    scheme, prefix, root = detect_scheme(sd)
    entries = _key_map(config, scheme, prefix, root, sd)

    missing, bad_shape, params, used = [], [], {}, set()
    for key, path, how, shape in entries:
        used.add(key)
        if key not in sd:
            missing.append(key)
            continue
        arr = _np(sd[key])
        if tuple(arr.shape) != tuple(shape):
            bad_shape.append(f"{key}: got {tuple(arr.shape)}, expected {tuple(shape)}")
            continue
        arr = np.asarray(arr, dtype=np.float32)
        if how == "T":
            arr = arr.T
        elif isinstance(how, tuple):
            kind, j = how
            w = config.hidden_size
            arr = arr[j * w : (j + 1) * w]
            if kind == "slice_T":
                arr = arr.T
        _set(params, path, np.ascontiguousarray(arr))

    unexpected = []
    if strict:
        ignorable_proj = {root + "text_projection.weight", prefix + "text_projection", prefix + "text_projection.weight"}
        for k in sd:
            if k in used or _IGNORED.match(k) or (config.projection_dim is None and k in ignorable_proj):
                continue
            unexpected.append(k)

    if missing or bad_shape or unexpected:
        lines = [f"cannot convert {scheme} CLIP text weights for {config}:"]
        if missing:
            lines.append(f"  missing keys ({len(missing)}): " + ", ".join(missing))
        if bad_shape:
            lines.append(f"  unexpected shapes ({len(bad_shape)}): " + "; ".join(bad_shape))
        if unexpected:
            lines.append(
                f"  unexpected keys ({len(unexpected)}; wrong config, e.g. layer count, or pass strict=False): "
                + ", ".join(sorted(unexpected))
            )
        raise ValueError("\n".join(lines))

    if isinstance(rng, int):
        rng = jax.random.PRNGKey(rng)
    init = numeric_init or jax.nn.initializers.normal(stddev=0.02)
    numeric = np.asarray(init(rng, (config.num_numeric, config.hidden_size), np.float32), dtype=np.float32)
    params["token_embedding"][NUMERIC] = numeric
    return params


def _read_state_dict(path: str | os.PathLike) -> dict:
    path = os.fspath(path)
    if path.endswith(".safetensors"):
        try:
            from safetensors.numpy import load_file
        except ImportError as e:  # pragma: no cover
            raise ImportError("reading .safetensors needs the 'safetensors' package (pip install safetensors)") from e
        return dict(load_file(path))
    if path.endswith((".pt", ".pth", ".bin", ".ckpt")):
        try:
            import torch
        except ImportError as e:
            raise ImportError(
                f"{path} is a PyTorch file and torch is not installed: convert it to .safetensors elsewhere "
                "(safetensors.torch.save_file(state_dict, 'model.safetensors')) or install torch"
            ) from e
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:
            try:  # OpenAI's released .pt files are TorchScript archives
                obj = torch.jit.load(path, map_location="cpu").state_dict()
            except Exception as e:
                raise ValueError(f"cannot read {path} as a torch state dict or TorchScript archive") from e
        if isinstance(obj, Mapping):
            for k in ("state_dict", "model", "module"):
                if k in obj and isinstance(obj[k], Mapping):
                    obj = obj[k]
                    break
        elif hasattr(obj, "state_dict"):
            obj = obj.state_dict()
        return {k: _np(v) for k, v in obj.items() if hasattr(v, "shape")}
    raise ValueError(f"unsupported weight file {path!r}: expected .safetensors, .pt, .pth, .bin or .ckpt")


def load_clip_text(
    path: str | os.PathLike, config: CLIPTextConfig | None = None, **kwargs
) -> tuple[CLIPTextConfig, dict]:
    """(config, params) from a ``.safetensors`` or torch (``.pt/.pth/.bin``) CLIP checkpoint.

    ``config`` defaults to the one inferred from the weight shapes; ``kwargs`` go to
    :func:`convert_clip_text_state_dict` (``numeric_init``, ``rng``, ``strict``).
    """
    sd = _read_state_dict(path)
    if config is None:
        config = infer_clip_text_config(sd)
    return config, convert_clip_text_state_dict(sd, config, **kwargs)


def init_numeric_from_words(
    params: Mapping,
    encode_fn: Callable[[str], Iterable[int]],
    *,
    tokens: Sequence[str] | None = None,
    exclude_ids: Iterable[int] = (),
) -> dict:
    """A copy of ``params`` whose numeric rows are the mean pretrained embedding of their words.

    Row ``i`` (token ``tokens[i]``, default ``text.numeric_tokens.all_tokens()``) becomes the mean of
    ``base[encode_fn(numeric_tokens.words(token))]``. ``encode_fn`` should return the BPE ids of the
    text without SOT/EOT (or list those in ``exclude_ids``); ids outside the base vocabulary are
    dropped. Accepts the ``params`` collection or ``{"params": ...}``.
    """
    wrapped = "params" in params and "token_embedding" not in params
    inner = params["params"] if wrapped else params
    emb = inner["token_embedding"]
    base = np.asarray(emb[BASE], dtype=np.float32)
    numeric = np.array(emb[NUMERIC], dtype=np.float32, copy=True)
    toks = tuple(tokens) if tokens is not None else numeric_tokens.all_tokens()
    if len(toks) != numeric.shape[0]:
        raise ValueError(f"{len(toks)} tokens but the numeric table has {numeric.shape[0]} rows")
    skip = set(int(i) for i in exclude_ids)
    for row, tok in enumerate(toks):
        text = numeric_tokens.words(tok)
        ids = [int(i) for i in encode_fn(text) if 0 <= int(i) < base.shape[0] and int(i) not in skip]
        if not ids:
            raise ValueError(f"encode_fn({text!r}) gave no usable base-vocabulary ids for {tok}")
        numeric[row] = base[ids].mean(axis=0)
    new_emb = {**emb, NUMERIC: numeric}
    new_inner = {**inner, "token_embedding": new_emb}
    return {**params, "params": new_inner} if wrapped else new_inner


__all__ = [
    "convert_clip_text_state_dict",
    "detect_scheme",
    "infer_clip_text_config",
    "init_numeric_from_words",
    "load_clip_text",
]
