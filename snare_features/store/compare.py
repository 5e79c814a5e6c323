"""Two encoder groups compared row for row: do my features match someone else's (SNARE's released ones, a
bf16 run, another machine's)?

For the objects and texts both groups hold (finished, good rows only), each row's cosine similarity and
largest absolute difference, for
  image         per (object, view), for the ShapeNetSem views both groups hold (matched by view number,
                from each group's `view` coordinate, else its `views` attribute: positions may differ)
  text_pooled   per annotation (what encode_text returns)
  text_tokens   per annotation, when both groups hold token features (a SNARE-release import holds none:
                attribute `text_tokens` false); a row's cosine is that of its worst token, and rows whose
                token counts differ are counted (`length_mismatch`), not compared
each summarised (min, p1, median, mean of the cosine; largest difference; the worst rows by name), plus the
fields of the encoder record (group attributes) that differ.

Values are compared in float64 from the stored dtype (a float16 group against a float32 one is fair).
The cosine is 1 - |a/|a| - b/|b||^2 / 2: exactly 1 for identical rows, accurate near 1.

Within tolerance T: every compared part has no non-finite row, no token-count mismatch and a smallest
cosine >= 1 - T. Record differences are information only (bf16 against fp32 must differ in `precision`).

`diff_groups(a, b)` returns a JSON-ready dict; `format_diff(result)` the text `snare-feat diff` prints.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from snare_features.errors import BadInputError, StoreError
from snare_features.store import FeatureStore, GroupReader
from snare_features.store.schema import EXTRACTIONS, views_spec

DEFAULT_TOLERANCE = 0.01
WORST = 5
BLOCK = 1024  # objects (or texts) read and compared at a time
_KEY = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:+-]*")  # a group key: no '/', not starting with '.' or '_'
# Group attributes that describe the layout of rows, not the encoder: never reported as differences.
_LAYOUT_ATTRS = frozenset({"created", "object_unit_rows", "text_unit_rows", "n_views", EXTRACTIONS})
# Record fields listed first (the ones that decide what a feature is), then the rest by name.
_FIRST = ("source", "model", "model_name", "pretrained", "pretrained_sha256", "pretrained_url", "weights_hash",
          "precision", "dtype", "views", "text_tokens", "identity.preprocess", "identity.features")
_MAX_DEPTH = 8


# -- which groups -------------------------------------------------------------------------------------------
def split_store_key(spec: str) -> tuple[str, str | None]:
    """'STORE:KEY' -> (STORE, KEY); 'STORE' -> (STORE, None).

    The key is what follows the first ':' of the last path component, when that is a valid group key
    (no '/'), so fsspec URLs keep their protocol: 'file:///x/f.zarr' and 's3://b/f.zarr' name a store,
    's3://b/f.zarr:KEY' and 'cache/f.zarr:KEY' a group. A local path that exists as given is a store,
    whatever its name holds."""
    if Path(spec).exists():
        return spec, None
    head, slash, name = spec.rpartition("/")
    store_name, colon, key = name.partition(":")
    if colon and (head or store_name) and _KEY.fullmatch(key):
        return head + slash + store_name, key
    return spec, None


def open_group(spec: str | Path | GroupReader, role: str = "group") -> GroupReader:
    """The group a 'STORE[:KEY]' names (a GroupReader is taken as it is); a store of several groups needs
    the key."""
    if isinstance(spec, GroupReader):
        return spec
    url, key = split_store_key(str(spec))
    store = FeatureStore(url)
    keys = store.keys()
    if key is None:
        if len(keys) != 1:
            raise BadInputError(f"{url}: holds {len(keys)} encoder groups ({', '.join(keys) or 'none'}); "
                                f"name one for {role} as {url}:KEY")
        key = keys[0]
    if key not in keys:
        raise StoreError(f"{url}: no encoder group {key!r} (groups: {', '.join(keys) or 'none'})")
    return store.group(key)


def group_views(group: GroupReader) -> list[int]:
    """The ShapeNetSem view number of each image position: the `view` coordinate, else the `views` attr
    (groups written before the coordinate). Either must give one distinct number per position."""
    n = int(group.array("image").shape[1])
    names = set(group.zgroup.array_keys())
    raw = group.array("view")[:] if "view" in names else group.attrs.get("views")
    try:
        views = [int(v) for v in raw]
    except (TypeError, ValueError):
        views = []
    if len(views) != n or len(set(views)) != n:
        raise StoreError(f"{_name(group)}: its view numbers {raw!r} do not name its {n} image positions")
    return views


def _name(group: GroupReader) -> str:
    return f"{group.store.url}:{group.key}"


def _has_tokens(group: GroupReader) -> bool:
    return group.attrs.get("text_tokens") is not False


def _check_comparable(a: GroupReader, b: GroupReader) -> None:
    for group in (a, b):
        writer = group.writer()
        if writer:
            raise StoreError(f"{_name(group)}: is being written by {writer}; compare it when that run has finished")
    dims = [("image features", "image_dim"), ("pooled text features", "embed_dim")]
    if _has_tokens(a) and _has_tokens(b):
        dims.append(("text token features", "text_width"))
    for what, attr in dims:
        da, db = _size(a, attr), _size(b, attr)
        if da != db:
            raise BadInputError(f"{_name(a)} has {what} of {da} dimensions, {_name(b)} of {db}: features of "
                                "different encoders cannot be compared row for row")


def _size(group: GroupReader, attr: str) -> int:
    """A feature size from the group's attributes (untrusted: a missing or odd one is a StoreError)."""
    try:
        return int(getattr(group, attr))
    except (KeyError, TypeError, ValueError):
        raise StoreError(f"{_name(group)}: attribute {attr} is missing or not a number; not a feature-store "
                         "group (`snare-feat verify` checks it)") from None


# -- numbers --------------------------------------------------------------------------------------------------
def cosine_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cosine similarity of each pair of rows (last axis), in float64: 1 - |a/|a| - b/|b||^2 / 2. Identical
    rows give exactly 1; a zero row against a non-zero one gives 0, two zero rows 1."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    na, nb = np.linalg.norm(a, axis=-1, keepdims=True), np.linalg.norm(b, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        ua, ub = np.where(na > 0, a / na, 0.0), np.where(nb > 0, b / nb, 0.0)
    cos = np.clip(1.0 - 0.5 * np.sum((ua - ub) ** 2, axis=-1), -1.0, 1.0)
    one_zero = (na[..., 0] > 0) != (nb[..., 0] > 0)
    return np.where(one_zero, 0.0, cos)


def max_abs_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Largest absolute difference of each pair of rows (last axis), in float64."""
    return np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)), axis=-1, initial=0.0)


def _num(x: float) -> float | None:
    """A JSON-safe number: non-finite as None."""
    return float(x) if math.isfinite(float(x)) else None


def summarise(cos: np.ndarray, diff: np.ndarray, names: Sequence[dict[str, Any]], worst: int) -> dict[str, Any]:
    """One part's summary: row count, cosine min / p1 / median / mean (finite rows), largest difference, the
    count of non-finite rows and the `worst` rows (lowest cosine, non-finite first) by name."""
    finite = np.isfinite(cos) & np.isfinite(diff)
    good_cos, good_diff = cos[finite], diff[finite]
    out: dict[str, Any] = {"rows": int(len(cos)), "nonfinite": int((~finite).sum())}
    if len(good_cos):
        out["cosine"] = {"min": float(good_cos.min()), "p1": float(np.percentile(good_cos, 1)),
                         "median": float(np.median(good_cos)), "mean": float(good_cos.mean())}
        out["max_abs_diff"] = {"max": float(good_diff.max()), "median": float(np.median(good_diff))}
    else:
        out["cosine"] = out["max_abs_diff"] = None
    order = np.argsort(np.where(finite, cos, -np.inf), kind="stable")[:worst]
    out["worst"] = [{**names[i], "cosine": _num(cos[i]), "max_abs_diff": _num(diff[i])} for i in order]
    return out


# -- reading both groups ------------------------------------------------------------------------------------
def _blocks(items: Sequence[str], block: int) -> Iterator[list[str]]:
    for lo in range(0, len(items), block):
        yield list(items[lo:lo + block])


def _in_order(group: GroupReader, kind: str, other: GroupReader) -> list[str]:
    """Ids (or texts) both groups hold, in the first group's store order."""
    theirs = other.rows(kind)
    return [i for i, _ in sorted(group.rows(kind).items(), key=lambda kv: kv[1]) if i in theirs]


def _compare_images(a: GroupReader, b: GroupReader, objects: list[str], va: list[int], vb: list[int], worst: int,
                    block: int) -> dict[str, Any] | None:
    """Per (object, view) row, for the views both hold (by view number), in A's view order."""
    views = [v for v in va if v in vb]
    if not objects or not views:
        return None
    pa, pb = [va.index(v) for v in views], [vb.index(v) for v in views]
    cos, diff = [], []
    for ids in _blocks(objects, block):
        ia, ib = a.read_images(ids)[:, pa], b.read_images(ids)[:, pb]
        cos.append(cosine_rows(ia, ib))
        diff.append(max_abs_rows(ia, ib))
    cos_all, diff_all = np.concatenate(cos), np.concatenate(diff)  # (objects, views)
    names = [{"object_id": o, "view": v} for o in objects for v in views]
    out = summarise(cos_all.ravel(), diff_all.ravel(), names, worst)
    out["per_view"] = [{"view": v, "min_cosine": _num(np.min(cos_all[:, k])),
                        "median_cosine": _num(np.median(cos_all[:, k])), "max_abs_diff": _num(np.max(diff_all[:, k]))}
                       for k, v in enumerate(views)]
    return out


def _compare_texts(a: GroupReader, b: GroupReader, texts: list[str], worst: int, block: int
                   ) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """Pooled features per text; token features per text where both groups hold them."""
    if not texts:
        return None, None
    tokens = _has_tokens(a) and _has_tokens(b)
    pooled_cos, pooled_diff, tok_cos, tok_diff, tok_texts, mismatched = [], [], [], [], [], 0
    for chunk in _blocks(texts, block):
        fa, fb = a.read_texts(chunk), b.read_texts(chunk)
        pooled_cos.append(cosine_rows(fa.pooled, fb.pooled))
        pooled_diff.append(max_abs_rows(fa.pooled, fb.pooled))
        if not tokens:
            continue
        for i, text in enumerate(chunk):
            n = int(fa.lengths[i])
            if n != int(fb.lengths[i]):
                mismatched += 1
                continue
            ta, tb = fa.tokens[i, :n], fb.tokens[i, :n]
            tok_cos.append(float(cosine_rows(ta, tb).min(initial=1.0)))
            tok_diff.append(float(max_abs_rows(ta, tb).max(initial=0.0)))
            tok_texts.append(text)
    pooled = summarise(np.concatenate(pooled_cos), np.concatenate(pooled_diff), [{"text": t} for t in texts], worst)
    if not tokens:
        which = " and ".join(_name(g) for g in (a, b) if not _has_tokens(g))
        return pooled, {"compared": False, "why": f"no token features in {which} (a SNARE-release import holds "
                                                  "pooled text only)"}
    tok = summarise(np.asarray(tok_cos), np.asarray(tok_diff), [{"text": t} for t in tok_texts], worst)
    tok.update(compared=True, length_mismatch=mismatched, row_cosine="the worst token of each row")
    return pooled, tok


# -- the record ---------------------------------------------------------------------------------------------
def _flatten(value: Any, prefix: str, out: dict[str, Any], depth: int = 0) -> None:
    if isinstance(value, dict) and value and depth < _MAX_DEPTH:
        for k, v in value.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out, depth + 1)
    else:
        out[prefix] = value


def record_differences(a: dict[str, Any], b: dict[str, Any]) -> list[dict[str, Any]]:
    """The encoder-record fields (group attributes, nested ones as dotted names) whose values differ: those
    that decide what a feature is first, then the rest by name; an absent field is None."""
    fa: dict[str, Any] = {}
    fb: dict[str, Any] = {}
    _flatten({k: v for k, v in a.items() if k not in _LAYOUT_ATTRS}, "", fa)
    _flatten({k: v for k, v in b.items() if k not in _LAYOUT_ATTRS}, "", fb)

    def rank(field: str) -> tuple[int, str]:
        for n, first in enumerate(_FIRST):
            if field == first or field.startswith(first + "."):
                return n, field
        return len(_FIRST), field

    fields = sorted(set(fa) | set(fb), key=rank)
    return [{"field": f, "a": _plain(fa.get(f)), "b": _plain(fb.get(f))} for f in fields if fa.get(f) != fb.get(f)]


def _plain(value: Any, depth: int = 0) -> Any:
    """An attribute value as strict JSON (attributes are untrusted: a NaN or an odd type becomes text)."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, (list, tuple)) and depth < _MAX_DEPTH:
        return [_plain(v, depth + 1) for v in value]
    if isinstance(value, dict) and depth < _MAX_DEPTH:
        return {str(k): _plain(v, depth + 1) for k, v in value.items()}
    return str(value)


def _describe(group: GroupReader, views: list[int]) -> dict[str, Any]:
    attrs = group.attrs
    return {"store": group.store.url, "key": group.key, "objects": len(group.rows("object")),
            "texts": len(group.rows("text")), "views": views, "dtype": attrs.get("dtype"),
            "precision": attrs.get("precision"), "source": attrs.get("source") or "extract",
            "text_tokens": _has_tokens(group),
            "complete": group.complete() and group.pending_force() is None}


# -- the comparison -----------------------------------------------------------------------------------------
def within_tolerance(result: dict[str, Any], tolerance: float) -> tuple[bool, list[str]]:
    """Whether every compared part has no non-finite row, no token-count mismatch and a smallest cosine of at
    least 1 - tolerance; and the parts that fail, each with why."""
    failing = []
    for part in ("image", "text_pooled", "text_tokens"):
        s = result.get(part)
        if not s or s.get("compared") is False:
            continue
        if s["nonfinite"]:
            failing.append(f"{part}: {s['nonfinite']} non-finite row(s)")
        if s.get("length_mismatch"):
            failing.append(f"{part}: {s['length_mismatch']} text(s) with another token count")
        if s["cosine"] is not None and s["cosine"]["min"] < 1.0 - tolerance:
            failing.append(f"{part}: min cosine {s['cosine']['min']:.6g} < {1.0 - tolerance:.6g}")
    return not failing, failing


def diff_groups(a: str | Path | GroupReader, b: str | Path | GroupReader, tolerance: float = DEFAULT_TOLERANCE,
                worst: int = WORST, block: int = BLOCK) -> dict[str, Any]:
    """Compare two encoder groups ('STORE[:KEY]' or GroupReaders) row for row (see the module docstring).

    Refused (BadInputError / StoreError, nothing compared): a missing store or key, a group being written,
    feature sizes that differ, no object (with a common view) and no text in common."""
    if not (0.0 <= tolerance <= 2.0):
        raise BadInputError(f"--tolerance {tolerance}: expected a number from 0 to 2 (a cosine distance)")
    ga, gb = open_group(a, "A"), open_group(b, "B")
    _check_comparable(ga, gb)
    objects, texts = _in_order(ga, "object", gb), _in_order(ga, "text", gb)
    va, vb = group_views(ga), group_views(gb)
    common_views = [v for v in va if v in vb]
    if not (objects and common_views) and not texts:
        views = f"views {va} and {vb} (none in common)" if objects else "no object"
        raise BadInputError(f"{_name(ga)} and {_name(gb)} have no rows in common ({views}, no text in common): "
                            "nothing to compare")
    image = _compare_images(ga, gb, objects, va, vb, worst, block)
    pooled, tokens = _compare_texts(ga, gb, texts, worst, block)
    result: dict[str, Any] = {
        "a": _describe(ga, va), "b": _describe(gb, vb),
        "common": {"objects": len(objects), "texts": len(texts), "views": common_views},
        "only_a": {"objects": len(ga.rows("object")) - len(objects), "texts": len(ga.rows("text")) - len(texts)},
        "only_b": {"objects": len(gb.rows("object")) - len(objects), "texts": len(gb.rows("text")) - len(texts)},
        "image": image, "text_pooled": pooled, "text_tokens": tokens,
        "record": record_differences(ga.attrs, gb.attrs),
        "tolerance": tolerance,
    }
    result["within_tolerance"], result["failing"] = within_tolerance(result, tolerance)
    return result


# -- text -----------------------------------------------------------------------------------------------------
def _short(value: Any, width: int = 60) -> str:
    text = "(none)" if value is None else str(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def _row_name(row: dict[str, Any]) -> str:
    if "object_id" in row:
        return f"{row['object_id']} view {row['view']}"
    return repr(_short(row["text"], 50))


def _identical(part: dict[str, Any]) -> bool:
    return not part["nonfinite"] and part["max_abs_diff"] is not None and part["max_abs_diff"]["max"] == 0


def _fmt(x: float | None, spec: str = ".4g") -> str:
    return "nan" if x is None else format(x, spec)


def _fmt_cos(x: float | None) -> str:
    """A cosine: six decimals, or 1-d where it is closer to 1 than six decimals show (float16 rounding)."""
    if x is None:
        return "nan"
    return f"1-{1 - x:.1e}" if 0 < 1 - x < 5e-7 else f"{x:.6f}"


def format_diff(result: dict[str, Any], max_fields: int = 15) -> str:
    """The comparison as `snare-feat diff` prints it: the two groups, what they share, one line per part,
    the worst rows, the record fields that differ and the verdict."""
    lines = []
    for side in ("a", "b"):
        g = result[side]
        lines.append(f"{side.upper()}: {g['store']}:{g['key']}  ({g['source']}, precision "
                     f"{_short(g['precision'], 30)}, {g['dtype']}; {g['objects']} objects x views "
                     f"{views_spec(g['views'])}, {g['texts']} texts"
                     f"{'' if g['complete'] else '; INCOMPLETE'})")
    c, oa, ob = result["common"], result["only_a"], result["only_b"]
    lines.append(f"in common: {c['objects']} objects x views {views_spec(c['views']) or 'none'}, {c['texts']} texts "
                 f"(only in A: {oa['objects']} objects, {oa['texts']} texts; only in B: {ob['objects']} objects, "
                 f"{ob['texts']} texts)")
    lines.append(f"{'':13}{'rows':>8}{'min cos':>11}{'p1 cos':>11}{'median':>11}{'max |diff|':>12}")
    for part, label in (("image", "image"), ("text_pooled", "text pooled"), ("text_tokens", "text tokens")):
        s = result[part]
        if s is None:
            lines.append(f"{label:13}{0:>8}  (nothing in common)")
        elif s.get("compared") is False:
            lines.append(f"{label:13}{'-':>8}  not compared: {s['why']}")
        else:
            cs, ds = s["cosine"] or {}, s["max_abs_diff"] or {}
            extra = f"  {s['nonfinite']} non-finite" if s["nonfinite"] else ""
            if s.get("length_mismatch"):
                extra += f"  {s['length_mismatch']} with another token count"
            lines.append(f"{label:13}{s['rows']:>8}{_fmt_cos(cs.get('min')):>11}{_fmt_cos(cs.get('p1')):>11}"
                         f"{_fmt_cos(cs.get('median')):>11}{_fmt(ds.get('max')):>12}{extra}")
    for part, label in (("image", "image rows"), ("text_pooled", "texts"), ("text_tokens", "texts (tokens)")):
        s = result[part]
        if s and s.get("compared") is not False and s["worst"] and not _identical(s):
            lines.append(f"worst {label} (cosine, max |diff|):")
            lines.extend(f"  {_row_name(r)}  {_fmt_cos(r['cosine'])}  {_fmt(r['max_abs_diff'])}" for r in s["worst"])
    record = result["record"]
    if record:
        lines.append(f"record fields that differ ({len(record)}; A | B, (none): absent or null):")
        for r in record[:max_fields]:
            lines.append(f"  {r['field']}: {_short(r['a'])} | {_short(r['b'])}")
        if len(record) > max_fields:
            lines.append(f"  ... and {len(record) - max_fields} more (--json lists them all)")
    else:
        lines.append("record fields that differ: none")
    tol = result["tolerance"]
    verdict = "yes" if result["within_tolerance"] else "NO: " + "; ".join(result["failing"])
    lines.append(f"within tolerance {tol:g} (min cosine >= {1 - tol:.6g} in every part): {verdict}")
    return "\n".join(lines)
