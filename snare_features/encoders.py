"""open_clip encoders: loading (name or config JSON; tag, checkpoint, local-dir or random init),
the encoder identity that keys the store, and the image / text feature functions."""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from snare_features import devices
from snare_features.errors import BadInputError
from snare_features.fileio import read_json
from snare_features.model_config import build_errors, check_model_config
from snare_features.store.schema import TextFeatures
from snare_features.text_cap import TEXT_CAP_SLACK, cap_text, token_chars

FEATURE_VERSION = 1  # bump when what a stored feature means changes
RANDOM_INIT_SEED = 0  # `--pretrained none` always builds the same weights
# torch has one global CPU generator per process: two threads seeding it and drawing init weights at once
# interleave their draws, and each gets other weights (and another store key). Random init holds this lock.
_RANDOM_INIT = threading.Lock()
PRECISIONS = dict(zip(devices.PRECISIONS, (None, torch.bfloat16, torch.float16), strict=True))  # autocast dtype


@dataclass(frozen=True)
class EncoderSpec:
    """What the user asked for; `load_encoder` turns it into a model and an identity."""

    model: str = "ViT-B-32"  # open_clip model name, or a path to an open_clip model-config JSON
    pretrained: str = "openai"  # open_clip tag | checkpoint path | local-dir:PATH | none
    device: str = "auto"  # auto | cpu | cuda[:N]
    precision: str = "fp32"  # auto | fp32 | bf16 | fp16 (autocast); auto: devices.auto_precision of the device

    def resolved_device(self) -> torch.device:
        """The device, parsed as the trainer and the CLI parse it (`snare_features.devices`)."""
        return devices.resolve_device(self.device)


def _model_name(spec: EncoderSpec) -> tuple[str, dict[str, Any] | None]:
    """open_clip name to build, and the config dict when the user gave a JSON file (checked here, before
    open_clip registers or builds it)."""
    import open_clip

    if spec.pretrained.startswith("local-dir:"):
        return spec.pretrained, None
    path = Path(spec.model)
    if spec.model.endswith(".json"):
        config = read_json(path, "model config JSON")
        check_model_config(config, str(path))
        open_clip.add_model_config(path)
        return path.stem, config
    if spec.model not in open_clip.list_models():
        raise BadInputError(
            f"unknown open_clip model {spec.model!r}: use a name from open_clip.list_models() "
            "or a path to a model-config JSON"
        )
    return spec.model, None


def _create(spec: EncoderSpec, name: str):
    import open_clip

    pretrained = spec.pretrained
    if pretrained.startswith("local-dir:"):
        local = Path(pretrained.removeprefix("local-dir:"))
        if not local.is_dir():
            raise BadInputError(f"{local}: local-dir for --pretrained not found")
        return open_clip.create_model_and_transforms(name)
    if pretrained.lower() == "none":
        with _RANDOM_INIT, torch.random.fork_rng(devices=[]):
            torch.manual_seed(RANDOM_INIT_SEED)
            return open_clip.create_model_and_transforms(name, pretrained=None)
    looks_like_path = any(sep in pretrained for sep in "/\\") or pretrained.endswith((".pt", ".bin", ".safetensors"))
    if looks_like_path and not Path(pretrained).is_file():
        raise BadInputError(f"{pretrained}: checkpoint file for --pretrained not found")
    tags = open_clip.list_pretrained_tags_by_model(name) if not looks_like_path else []
    if not looks_like_path and pretrained not in tags:
        raise BadInputError(
            f"--pretrained {pretrained!r} is not an open_clip tag of {name} (known: {', '.join(tags) or 'none'}); "
            "give a tag, a checkpoint path, local-dir:PATH, or none"
        )
    try:
        return open_clip.create_model_and_transforms(name, pretrained=pretrained)
    except Exception as err:  # download or cache miss: say how to get the weights
        if looks_like_path:
            raise BadInputError(f"{pretrained}: could not load checkpoint ({err})") from None
        raise BadInputError(
            f"could not get weights {name}/{pretrained} ({type(err).__name__}: {err}). With no internet, fetch "
            f"them where there is: python -c \"import open_clip; open_clip.create_model('{name}', "
            f"pretrained='{pretrained}')\" fills ~/.cache/huggingface; copy that cache here, or pass "
            "--pretrained /path/to/checkpoint.pt (a state_dict saved with torch.save) or --pretrained "
            "local-dir:DIR; --pretrained none builds random weights. HF_HUB_OFFLINE=1 fails fast with no network."
        ) from None


def state_dict_hash(model: torch.nn.Module) -> str:
    """Content hash of the weights, independent of where they were loaded from."""
    digest = hashlib.blake2b(digest_size=16)
    for name, tensor in sorted(model.state_dict().items()):
        t = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


def _json_hash(obj: Any) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True, default=str).encode(), digest_size=16).hexdigest()


class Encoder:
    """A loaded open_clip model with its preprocess, tokenizer and identity."""

    def __init__(self, spec: EncoderSpec) -> None:
        import open_clip

        devices.check_precision(spec.precision)
        self.device = spec.resolved_device()  # refused before the model is built
        # auto is made concrete for this device: the identity, the key and the group's record hold what ran
        self.spec = replace(spec, precision=devices.resolve_precision(spec.precision, self.device))
        name, user_config = _model_name(spec)
        with build_errors(spec.model if user_config is not None else None):
            model, _, preprocess = _create(spec, name)
            self.tokenizer = open_clip.get_tokenizer(name)
        self.model = model.to(self.device).eval()
        self.preprocess = preprocess
        self.model_config = user_config or open_clip.get_model_config(name) or {}
        self.model_name = name
        self._text = getattr(self.model, "text", self.model)  # CustomTextCLIP keeps the tower in .text
        for part in ("token_embedding", "positional_embedding", "transformer", "ln_final", "attn_mask"):
            if getattr(self._text, part, None) is None:
                raise BadInputError(
                    f"model {name}: its text tower has no {part}; token features need a CLIP text transformer")
        rows, tokenizer_vocab = self._text.token_embedding.num_embeddings, getattr(self.tokenizer, "vocab_size", 0)
        if user_config is not None and isinstance(tokenizer_vocab, int) and tokenizer_vocab > rows:
            raise BadInputError(f"{spec.model}: text_cfg.vocab_size ({rows}) is smaller than its tokenizer's "
                                f"vocabulary ({tokenizer_vocab}); token ids beyond it would fail at encoding")

    # -- identity -------------------------------------------------------------------------------
    @cached_property
    def weights_hash(self) -> str:
        return state_dict_hash(self.model)

    @property
    def preprocess_config(self) -> dict[str, Any]:
        cfg = getattr(self.model.visual, "preprocess_cfg", None)
        return dict(cfg) if cfg else {"transform": repr(self.preprocess)}

    @property
    def image_dim(self) -> int:
        return int(self.model_config.get("embed_dim") or self.model.visual.output_dim)

    @property
    def text_width(self) -> int:
        return int(self._text.ln_final.weight.shape[0])

    @property
    def context_length(self) -> int:
        return int(self._text.positional_embedding.shape[0])

    def identity(self, views: tuple[int, ...], dtype: str) -> dict[str, Any]:
        """Everything that decides what a stored feature is; its hash is the store group key."""
        return {
            "model_config": self.model_config,
            "weights": self.weights_hash,
            "preprocess": self.preprocess_config,
            "features": {
                "version": FEATURE_VERSION,
                "image": "encode_image, projected, not normalised",
                "text": "ln_final tokens SOT..EOT (transformer width) + encode_text pooled",
                "views": list(views),
                "precision": self.spec.precision,
                "dtype": dtype,
            },
        }

    def key(self, views: tuple[int, ...], dtype: str) -> str:
        model = self.model_name.removeprefix("local-dir:").replace("/", "_")[-40:]
        return f"{model}-{_json_hash(self.identity(views, dtype))[:16]}"

    # -- features -------------------------------------------------------------------------------
    def _autocast(self):
        dtype = PRECISIONS[self.spec.precision]
        return torch.autocast(self.device.type, dtype=dtype, enabled=dtype is not None)

    @cached_property
    def decode_transform(self) -> Callable[[Image.Image], torch.Tensor]:
        """What decoders apply to each view: the preprocess's CPU half, ending in uint8 (normalised by
        `encode_images` on the device: a quarter of the bytes across processes and to the GPU), or, when the
        preprocess does not split (`decode.split_preprocess`), the whole preprocess (float32)."""
        from snare_features.decode import split_preprocess

        return split_preprocess(self.preprocess) or self.preprocess

    @torch.inference_mode()
    def encode_images(self, images: torch.Tensor) -> np.ndarray:
        """Images (n, 3, H, W) -> projected embeddings (n, image_dim) float32. uint8 images (from
        `decode_transform`) are normalised here, on the encoder's device; float ones are taken as preprocessed."""
        images = images.to(self.device, non_blocking=True)
        if images.dtype == torch.uint8:
            split = self.decode_transform
            if not hasattr(split, "normalise"):
                raise TypeError(f"uint8 images, but the preprocess of {self.model_name} does not split: decode "
                                "with encoder.decode_transform")
            images = split.normalise(images)
        with self._autocast():
            out = self.model.encode_image(images)
        return out.float().cpu().numpy()

    @cached_property
    def text_char_cap(self) -> int:
        """Non-whitespace characters of a text that are tokenised: more cannot fit the context (see
        TEXT_CAP_SLACK), and tokenising all of a 10 MB text cost 15 s (a 10 MB word, BPE being quadratic in a
        word's length, hours)."""
        return self.context_length * token_chars(self.tokenizer) * TEXT_CAP_SLACK

    def tokenize(self, texts: list[str]) -> tuple[torch.Tensor, int]:
        """Token ids (n, context_length) and how many texts did not fit the context (truncated). Each text is
        first cut to `text_char_cap` non-whitespace characters (those cut count as truncated), so the work per
        text is bounded; a text that fits the context tokenises exactly as uncut."""
        capped = [cap_text(t, self.text_char_cap) for t in texts]
        ids = self.tokenizer([text for text, _ in capped])
        inner = getattr(self.tokenizer, "encode", None)
        pad = getattr(self.tokenizer, "pad_token_id", None)
        pad = 0 if pad is None else pad  # open_clip's fill id (SimpleTokenizer pads with 0)
        truncated = 0
        for row, (text, cut) in zip(ids, capped, strict=True):
            if cut:
                truncated += 1
            elif inner is not None and int(row[-1]) != pad:  # a row with padding left did fit: no second encode
                truncated += len(inner(text)) + 2 > self.context_length
        return ids, truncated

    @torch.inference_mode()
    def encode_texts(self, texts: list[str]) -> TextFeatures:
        """Token-level post-ln_final features, cut to the longest text (the mask is causal, so the
        outputs equal those of the full context), plus the pooled encode_text embedding. Text beyond the
        context is cut: a text is read up to `text_char_cap` non-whitespace characters (5544 for CLIP) and
        its tokens up to context_length (77); such texts are counted in n_truncated."""
        tower = self._text
        ids, truncated = self.tokenize(texts)
        lengths = ids.argmax(dim=-1) + 1  # EOT has the highest id in CLIP's vocabulary
        cut = int(lengths.max())
        ids = ids[:, :cut].to(self.device)
        with self._autocast():
            cast = tower.transformer.get_cast_dtype()
            x = tower.token_embedding(ids).to(cast) + tower.positional_embedding[:cut].to(cast)
            x = tower.transformer(x, attn_mask=tower.attn_mask[:cut, :cut])
            x = tower.ln_final(x)
            pooled = x[torch.arange(x.shape[0], device=x.device), lengths.to(self.device) - 1]
            projection = tower.text_projection
            if projection is not None:
                pooled = projection(pooled) if isinstance(projection, torch.nn.Linear) else pooled @ projection
        keep = torch.arange(cut, device=x.device)[None, :] < lengths.to(self.device)[:, None]
        tokens = (x.float() * keep[..., None]).cpu().numpy()
        return TextFeatures(tokens, lengths.numpy().astype(np.int32), ids.cpu().numpy().astype(np.int32),
                            pooled.float().cpu().numpy(), truncated)


def load_encoder(spec: EncoderSpec) -> Encoder:
    """Build the encoder the spec names (fails with a clear message offline or on bad input)."""
    return Encoder(spec)


def spec_dict(spec: EncoderSpec) -> dict[str, str]:
    return asdict(spec)
