"""``tempsample ingest rlds``: TFDS/RLDS episode datasets (as Open-X ships them) into a store.

A TFDS dataset directory (e.g. ``bridge/0.1.0/``) holds ``dataset_info.json``,
``features.json`` and TFRecord shards ``<name>-<split>.tfrecord-00000-of-00064``. Each record
is one episode: a ``tf.train.Example`` whose step features are flattened and concatenated over
the episode (``steps/observation/state`` holds ``T * 7`` floats, ``steps/is_first`` ``T``
ints, ``steps/language_instruction`` ``T`` strings, encoded images ``T`` byte strings), or a
``tf.train.SequenceExample`` with one ``Feature`` per step in its ``feature_lists``.
Everything is read without TensorFlow (:mod:`tempsample_rs.ingest.tfrecord`).

- Features: the step leaves of ``features.json`` (``Tensor``/``Scalar``/``ClassLabel``) with
  a fixed shape and a numeric dtype, named with ``.`` (``observation.state``,
  ``action.world_vector``, ``is_first``, ``reward``). ``Image`` leaves (encoded bytes), text,
  variable shapes and episode-level features are listed and skipped. Without
  ``features.json``, the schema is inferred from the first record (float_list -> float32,
  int64_list -> int64, ``is_*`` -> bool, shape = values per step).
- Steps per episode: ``len(steps/is_first)`` (or ``is_last``, or the first declared feature);
  every feature must hold exactly ``T * prod(shape)`` values.
- Task: the episode's language instruction: the keys of :data:`INSTRUCTION_KEYS` the schema
  has (``steps/language_instruction``, ``steps/observation/natural_language_instruction``,
  ..., ``steps/language_instruction_2``) are tried in that order, per episode, and the first
  non-empty value is used, with leading and trailing whitespace stripped (``" pick up "`` and
  ``"pick up"`` are one task); ``sources.json`` counts which key each episode's came from
  (``instruction_keys_used``). ``--instruction-key`` names the one key to read. Episodes
  without one get ``--task`` (default: the dataset name). ``--task-from dataset`` makes the
  whole dataset one task.
- Episodes with 0 steps are skipped and counted in the report.
- Checks: TFRecord CRCs and framing, the protobuf wire format, the set of shard files of the
  split against their ``-of-NNNNN`` names and ``dataset_info.json`` (a missing, extra or
  duplicated shard is refused; ``--allow-partial`` reads what is there and says what is
  not), per-shard record counts against ``dataset_info.json``, and every feature's length and
  value range. ``--strict`` also refuses step features it would skip for an unknown type,
  dtype or encoding. Errors are
  :class:`~tempsample_rs.IngestError` naming the file, the record (episode) and the field.

Example::

    tempsample ingest rlds /data/openx/bridge/0.1.0 --out stores/bridge
    tempsample ingest rlds bridge=/data/bridge/0.1.0 fractal=/data/fractal/0.1.0 \\
        --features common --out stores/mix
"""

from __future__ import annotations

import argparse
import copy
import math
import re
import sys
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from tempsample_rs.errors import IngestError
from tempsample_rs.ingest.combine import SourceEpisode, add_common_arguments, run_cli
from tempsample_rs.ingest.guard import guard_episodes, guard_init
from tempsample_rs.ingest.tfrecord import (
    ProtoError,
    RawFeature,
    Record,
    parse_record,
    read_records,
)
from tempsample_rs.jsonfile import read_json
from tempsample_rs.store import DTYPES

__all__ = ["INSTRUCTION_KEYS", "RLDSReader", "add_parser", "open_reader", "run"]

#: Step keys (relative to ``steps/``) tried, in order, for the language instruction.
INSTRUCTION_KEYS = (
    "language_instruction",
    "observation/natural_language_instruction",
    "observation/language_instruction",
    "language_instruction_2",
)
_EPISODE_INSTRUCTION_KEYS = ("episode_metadata/language_instruction",)
_NUMERIC = frozenset(DTYPES)
_FILE_RE = re.compile(
    r"^(?P<ds>.+)-(?P<split>[^-.]+)\.(?:tfrecord|array_record)"
    r"(?:-(?P<shard>\d+)-of-(?P<num>\d+))?(?:\.gz)?$"
)


def _inflate(data: bytes, size: int, where: str) -> bytes:
    """zlib-decompresses one tensor of ``size`` bytes, stopping at ``size + 1``: a tensor that
    inflates to more than its declared shape is refused before the excess is made."""
    import zlib

    d = zlib.decompressobj()
    try:
        out = d.decompress(data, size + 1)
    except zlib.error as exc:
        raise IngestError(f"{where}: bad zlib data: {exc}") from None
    if len(out) > size:
        raise IngestError(
            f"{where}: a zlib tensor inflates to more than the {size} bytes its shape declares"
        )
    if not d.eof:
        raise IngestError(f"{where}: zlib tensor is truncated ({len(out)} of {size} bytes)")
    return out


class _Leaf:
    """One step feature: its record key (relative to ``steps/``), store name and decoding."""

    __slots__ = ("key", "name", "dtype", "shape", "encoding")

    def __init__(self, key: str, dtype: str, shape: List[int], encoding: str = "none") -> None:
        self.key = key
        self.name = key.replace("/", ".")
        self.dtype = dtype
        self.shape = shape
        self.encoding = encoding

    @property
    def size(self) -> int:
        return math.prod(self.shape)


def _walk(node: Any, path: List[str], in_steps: bool, out: List[Tuple[str, bool, Dict]]) -> None:
    """Collects ``(key, is_step, leaf spec)`` from a TFDS features.json tree."""
    if not isinstance(node, dict):
        return
    if "featuresDict" in node:
        for k, child in (node["featuresDict"].get("features") or {}).items():
            _walk(child, [*path, k], in_steps, out)
    elif "sequence" in node:
        _walk((node["sequence"] or {}).get("feature"), path, True, out)
    else:
        out.append(("/".join(path), in_steps, node))


def _shard_set_problems(
    files: List[Tuple[Optional[int], Optional[int], Path]], lengths: Optional[List[int]]
) -> List[str]:
    """What is wrong with one split's shard files: ``(shard, of, path)`` from the names
    (``None`` for a name without ``-NNNNN-of-NNNNN``) against each other and against
    ``dataset_info.json``'s ``shardLengths``."""
    problems: List[str] = []
    totals = {of for _, of, _ in files if of is not None}
    if len(totals) > 1:
        problems.append(f"names disagree on the shard count ({sorted(totals)})")
    expected = len(lengths) if lengths is not None else (totals.pop() if len(totals) == 1 else None)
    if lengths is not None and totals and len(lengths) not in totals:
        problems.append(
            f"names say -of-{sorted(totals)[0]:05d}, dataset_info.json lists {len(lengths)} "
            "shard lengths"
        )
    by_shard: Dict[int, List[Path]] = {}
    for shard, _, p in files:
        by_shard.setdefault(shard or 0, []).append(p)
    dupes = [
        f"shard {k}: {', '.join(p.name for p in v)}"
        for k, v in sorted(by_shard.items())
        if len(v) > 1
    ]
    if dupes:
        problems.append("duplicated shard(s): " + "; ".join(dupes))
    if expected is not None:
        missing = [k for k in range(expected) if k not in by_shard]
        extra = [k for k in by_shard if k >= expected]
        if missing:
            problems.append(f"missing shard(s) {_ranges(missing)} of {expected}")
        if extra:
            problems.append(f"extra shard(s) {_ranges(sorted(extra))} beyond {expected}")
    return problems


def _ranges(values: List[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"`` (the first 10 runs)."""
    runs: List[List[int]] = []
    for v in values:
        if runs and v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:10])
    return text + (", ..." if len(runs) > 10 else "")


def _dims(spec: Dict[str, Any]) -> Optional[List[int]]:
    shape = spec.get("shape") or {}
    dims = shape.get("dimensions", []) if isinstance(shape, dict) else shape
    try:
        out = [int(d) for d in dims]
    except (TypeError, ValueError):
        return None
    return out if all(d >= 0 for d in out) else None


class RLDSReader:
    """Reads the episodes of one TFDS/RLDS dataset directory.

    Args:
        root: Directory holding the TFRecord shards (and ideally ``dataset_info.json`` and
            ``features.json``).
        name: Dataset name (task namespace); default: ``dataset_info.json``'s ``name``, else
            the directory name.
        split: Split to read (``"train"``, ``"val"``, ...); ``None``: ``train`` if present,
            else every split; ``"all"``: every split.
        task: Task for episodes without an instruction (default: ``name``).
        instruction_key: Step key (e.g. ``"language_instruction"``) or top-level key of the
            instruction; default: the first of :data:`INSTRUCTION_KEYS` present.
        task_from: ``"instruction"`` (each instruction is a task) or ``"dataset"`` (one task).
        max_episodes: Read only the first N episodes.
        verify_crc: Check TFRecord CRCs (default true). Off is unsafe: a flipped bit in a
            payload then ingests silently as a wrong value.
        strict: Refuse step features of a type, dtype or encoding this reader does not
            import (default: skip them, listed in ``skipped`` and in the ingest report).
        allow_partial: Read a split whose shard files do not match ``dataset_info.json`` and
            their ``-of-NNNNN`` names (missing, extra or duplicated shards); the mismatch is
            printed and recorded in ``metadata["partial"]``. Default: refuse it.

    Attributes are those of :class:`~tempsample_rs.ingest.combine.SourceReader`.
    """

    format = "rlds"

    @guard_init
    def __init__(
        self,
        root: Any,
        name: Optional[str] = None,
        *,
        split: Optional[str] = None,
        task: Optional[str] = None,
        instruction_key: Optional[str] = None,
        task_from: str = "instruction",
        max_episodes: Optional[int] = None,
        verify_crc: bool = True,
        strict: bool = False,
        allow_partial: bool = False,
    ) -> None:
        self.path = Path(root)
        if not self.path.is_dir():
            raise IngestError(f"{self.path}: not a directory")
        if task_from not in ("instruction", "dataset"):
            raise IngestError(f"task_from = {task_from!r}; expected 'instruction' or 'dataset'")
        info_path = self.path / "dataset_info.json"
        self._info = self._load_json(info_path) if info_path.exists() else {}
        self.name = name or str(self._info.get("name") or self.path.resolve().name)
        self._default_task = task or self.name
        self._task_from = task_from
        self._verify_crc = verify_crc
        self._max = max_episodes
        self._allow_partial = allow_partial
        self.partial: List[str] = []
        self._files = self._find_files(split)
        self._first_episode = 0  # record number of the first file's first record
        self.unit: Optional[Dict[str, Any]] = None  # set on a unit reader (unit_reader)
        self.skipped: Dict[str, str] = {}
        features_path = self.path / "features.json"
        self._leaves: List[_Leaf] = []
        self._instruction_key = instruction_key
        self._unsupported: List[str] = []
        self._text_keys: List[str] = []
        if features_path.exists():
            self._schema_from_features_json(features_path)
        else:
            self._schema_from_first_record()
        # Instruction keys tried in order: the given one, else each known key the schema has.
        self._keys: List[str] = (
            [instruction_key]
            if instruction_key is not None
            else [k for k in INSTRUCTION_KEYS if k in self._text_keys]
        )
        self._instruction_key = self._keys[0] if self._keys else None
        for key in self._keys:
            if key.replace("/", ".") in self.skipped:
                self.skipped[key.replace("/", ".")] = "text feature (used as the task)"
        if strict and self._unsupported:
            raise IngestError(
                f"{features_path}: strict: step feature(s) this reader cannot import: "
                + "; ".join(f"{n}: {self.skipped[n]}" for n in self._unsupported)
                + " (without --strict they are skipped and listed in the report)"
            )
        if not self._leaves:
            raise IngestError(
                f"{self.path}: no numeric step features to import "
                f"(skipped: {', '.join(self.skipped) or '-'})"
            )
        self.features: Dict[str, Dict[str, Any]] = {
            leaf.name: {"dtype": leaf.dtype, "shape": list(leaf.shape)} for leaf in self._leaves
        }
        total = sum(n for _, n in self._files if n is not None)
        known = all(n is not None for _, n in self._files)
        self.num_episodes: Optional[int] = total if known else None
        if self._max is not None:
            self.num_episodes = (
                min(self._max, total) if self.num_episodes is not None else self._max
            )
        self.metadata: Dict[str, Any] = {
            "fps": None,
            "tfds_name": self._info.get("name"),
            "tfds_version": self._info.get("version"),
            "split": self._split,
            "files": [p.name for p, _ in self._files],
            "instruction_key": self._instruction_key,
            "instruction_keys_used": {},
            "instruction_varies_episodes": 0,
            "empty_episodes_skipped": [],
            "partial": list(self.partial) or None,
        }

    # -- discovery -------------------------------------------------------------------------

    @staticmethod
    def _load_json(path: Path) -> Dict[str, Any]:
        try:
            out = read_json(path, IngestError)
        except FileNotFoundError:
            raise IngestError(f"{path}: file not found") from None
        if not isinstance(out, dict):
            raise IngestError(f"{path}: expected a JSON object")
        return out

    def _find_files(self, split: Optional[str]) -> List[Tuple[Path, Optional[int]]]:
        found: Dict[str, List[Tuple[Optional[int], Optional[int], Path]]] = {}
        for p in sorted(self.path.iterdir()):
            m = _FILE_RE.match(p.name)
            if not m or not p.is_file():
                continue
            if ".array_record" in p.name:
                raise IngestError(
                    f"{p}: ArrayRecord shards are not supported (TFRecord only); re-export "
                    "the dataset with file_format='tfrecord'"
                )
            shard = int(m["shard"]) if m["shard"] is not None else None
            of = int(m["num"]) if m["num"] is not None else None
            found.setdefault(m["split"], []).append((shard, of, p))
        if not found:
            raise IngestError(
                f"{self.path}: no TFRecord shards (*-<split>.tfrecord-NNNNN-of-NNNNN) found"
            )
        if split is None:
            split = "train" if "train" in found else "all"
        if split != "all" and split not in found:
            raise IngestError(
                f"{self.path}: no files of split {split!r}; splits: {', '.join(sorted(found))}"
            )
        self._split = split
        splits = sorted(found) if split == "all" else [split]
        lengths: Dict[str, List[int]] = {}
        for s in self._info.get("splits", []) or []:
            if isinstance(s, dict) and "name" in s and "shardLengths" in s:
                try:
                    lengths[s["name"]] = [int(x) for x in s["shardLengths"]]
                except (TypeError, ValueError):
                    pass
        out: List[Tuple[Path, Optional[int]]] = []
        for s in splits:
            shard_lengths = lengths.get(s)
            problems = _shard_set_problems(found[s], shard_lengths)
            if problems and not self._allow_partial:
                raise IngestError(
                    f"{self.path}: split {s!r}: the shard files do not match "
                    f"{'dataset_info.json and ' if shard_lengths is not None else ''}their "
                    f"-of-NNNNN names: {'; '.join(problems)} (pass --allow-partial to read "
                    "the shards that are there)"
                )
            if problems:
                for msg in problems:
                    self.partial.append(f"split {s!r}: {msg}")
                    print(f"WARNING: {self.path}: split {s!r} is partial: {msg}", file=sys.stderr)
            for shard, _of, p in sorted(found[s], key=lambda x: (x[0] or 0, x[2].name)):
                shard = shard or 0
                n = None
                if shard_lengths is not None and shard < len(shard_lengths):
                    n = shard_lengths[shard]
                out.append((p, n))
        return out

    def _schema_from_features_json(self, path: Path) -> None:
        tree = self._load_json(path)
        leaves: List[Tuple[str, bool, Dict]] = []
        _walk(tree, [], False, leaves)
        if not any(is_step for _, is_step, _ in leaves):
            raise IngestError(f"{path}: no 'steps' sequence feature (not an RLDS dataset?)")
        texts: List[str] = []
        for key, is_step, node in leaves:
            full = key
            rel = key[len("steps/") :] if is_step and key.startswith("steps/") else key
            cls = str(node.get("pythonClassName", "?")).rsplit(".", 1)[-1]
            if not is_step:
                self.skipped[full] = f"episode-level {cls} feature: not imported"
                continue
            name = rel.replace("/", ".")
            if "image" in node:
                spec = node["image"] or {}
                self.skipped[name] = (
                    f"image feature {_dims(spec)} ({spec.get('encodingFormat', 'encoded')} "
                    "bytes): no image decoder yet"
                )
                continue
            if "text" in node:
                texts.append(rel)
                self.skipped[name] = "text feature"
                continue
            if "classLabel" in node:
                self._leaves.append(_Leaf(rel, "int64", []))
                continue
            if "tensor" in node:
                spec = node["tensor"] or {}
                dtype = str(spec.get("dtype", "?"))
                dims = _dims(spec)
                encoding = str(spec.get("encoding", "none")).lower()
                if dtype == "string":
                    texts.append(rel)
                    self.skipped[name] = "string tensor"
                elif dtype not in _NUMERIC:
                    self.skipped[name] = f"dtype {dtype!r} is not numeric"
                    self._unsupported.append(name)
                elif dims is None:
                    self.skipped[name] = f"shape {spec.get('shape')} is not fixed"
                elif encoding not in ("none", "bytes", "zlib"):
                    self.skipped[name] = f"tensor encoding {encoding!r} is not supported"
                    self._unsupported.append(name)
                else:
                    self._leaves.append(_Leaf(rel, dtype, dims, encoding))
                continue
            self.skipped[name] = f"{cls} feature: not supported"
            self._unsupported.append(name)
        self._text_keys = texts

    def _schema_from_first_record(self) -> None:
        path = self._files[0][0]
        try:
            data = next(iter(read_records(path, verify_crc=self._verify_crc)))
        except StopIteration:
            raise IngestError(f"{path}: no records to infer the schema from") from None
        record = self._parse(data, path, 0, 0)
        steps = self._step_features(record)
        t = self._num_steps(record, steps, path, 0, 0)
        texts = []
        for rel, raw in sorted(steps.items()):
            name = rel.replace("/", ".")
            if isinstance(raw, list):
                kinds = {f.kind for f in raw}
                kind = kinds.pop() if len(kinds) == 1 else "mixed"
                per_step = len(raw[0].values()) if raw else 0
                total = per_step * len(raw)
            else:
                kind = raw.kind
                total = len(raw.values())
                per_step = total // t if t else 0
            if kind == "bytes_list":
                texts.append(rel)
                self.skipped[name] = "bytes feature (text or encoded image)"
                continue
            if kind not in ("float_list", "int64_list") or per_step * t != total:
                self.skipped[name] = f"{kind} with {total} values for {t} steps"
                continue
            dtype = "float32" if kind == "float_list" else "int64"
            if rel.rsplit("/", 1)[-1].startswith("is_"):
                dtype = "bool"
            self._leaves.append(_Leaf(rel, dtype, [] if per_step == 1 else [per_step]))
        self.skipped.setdefault("(schema)", "no features.json: inferred from the first record")
        self._text_keys = texts

    # -- records ---------------------------------------------------------------------------

    @staticmethod
    def _parse(data: bytes, path: Path, index: int, episode: int) -> Record:
        try:
            return parse_record(data)
        except ProtoError as exc:
            raise IngestError(
                f"{path}: record {index} (episode {episode}): not a tf.train.Example: {exc}"
            ) from None

    @staticmethod
    def _step_features(record: Record) -> Dict[str, Any]:
        """Step features relative to ``steps/``: RawFeature (Example) or list (per step)."""
        out: Dict[str, Any] = {}
        if record.kind == "sequence_example":
            for k, v in record.feature_lists.items():
                out[k[len("steps/") :] if k.startswith("steps/") else k] = v
            return out
        for key, feat in record.features.items():
            if key.startswith("steps/"):
                out[key[len("steps/") :]] = feat
        return out

    def _num_steps(
        self, record: Record, steps: Dict[str, Any], path: Path, index: int, episode: int
    ) -> int:
        where = f"{path}: record {index} (episode {episode})"
        if record.kind == "sequence_example":
            lengths = {k: len(v) for k, v in steps.items()}
            if not lengths:
                raise IngestError(f"{where}: no feature_lists")
            distinct = set(lengths.values())
            if len(distinct) != 1:
                raise IngestError(f"{where}: feature lists have different step counts {lengths}")
            return distinct.pop()
        for key in ("is_first", "is_last", "is_terminal"):
            if key in steps:
                return len(steps[key].values())
        for leaf in self._leaves:
            if leaf.key in steps and leaf.encoding == "none":
                n = len(steps[leaf.key].values())
                return n // leaf.size if leaf.size else 0
        raise IngestError(
            f"{where}: cannot tell the number of steps (no field steps/is_first, steps/is_last "
            "or declared feature)"
        )

    def _decode(self, leaf: _Leaf, raw: Any, t: int, where: str) -> np.ndarray:
        field = f"field 'steps/{leaf.key}'"
        items: List[RawFeature] = list(raw) if isinstance(raw, list) else [raw]
        target = np.dtype(leaf.dtype)
        if leaf.encoding in ("bytes", "zlib"):
            chunks: List[bytes] = []
            for f in items:
                if f.kind != "bytes_list":
                    raise IngestError(
                        f"{where}: {field} is {f.kind}, expected bytes_list ({leaf.encoding})"
                    )
                chunks.extend(f.values())  # type: ignore[arg-type]
            want = t * leaf.size * target.itemsize
            if leaf.encoding == "zlib":
                if len(chunks) != t:
                    raise IngestError(
                        f"{where}: {field} holds {len(chunks)} tensors, expected {t} "
                        f"(shape {leaf.shape}, {leaf.dtype})"
                    )
                size = leaf.size * target.itemsize
                chunks = [_inflate(c, size, f"{where}: {field}") for c in chunks]
            blob = b"".join(chunks)
            if len(chunks) != t or len(blob) != want:
                raise IngestError(
                    f"{where}: {field} holds {len(chunks)} tensors / {len(blob)} bytes, "
                    f"expected {t} / {want} (shape {leaf.shape}, {leaf.dtype})"
                )
            return (
                np.frombuffer(blob, dtype=target.newbyteorder("<"))
                .astype(target)
                .reshape((t, *leaf.shape))
            )
        want_kind = "float_list" if target.kind == "f" else "int64_list"
        parts: List[np.ndarray] = []
        for f in items:
            if f.kind != want_kind and not (f.kind == "empty" and leaf.size == 0):
                raise IngestError(
                    f"{where}: {field} is {f.kind}, expected {want_kind} ({leaf.dtype})"
                )
            parts.append(np.asarray(f.values()))
        if isinstance(raw, list):
            bad = [i for i, p in enumerate(parts) if len(p) != leaf.size]
            if bad:
                raise IngestError(
                    f"{where}: {field} step {bad[0]} holds {len(parts[bad[0]])} values, "
                    f"expected {leaf.size} (shape {leaf.shape})"
                )
            values = np.concatenate(parts) if parts else np.zeros(0)
        else:
            values = parts[0]
        if len(values) != t * leaf.size:
            raise IngestError(
                f"{where}: {field} holds {len(values)} values, expected {t} steps x "
                f"{leaf.size} = {t * leaf.size} (shape {leaf.shape})"
            )
        if target.kind == "b":
            bad_i = np.flatnonzero((values != 0) & (values != 1))
            if bad_i.size:
                raise IngestError(
                    f"{where}: {field}: value {values[bad_i[0]]} at step "
                    f"{bad_i[0] // max(leaf.size, 1)} is not a bool"
                )
        out = values.astype(target)
        if target.kind in "iu" and out.dtype != values.dtype:
            bad_i = np.flatnonzero(out.astype(values.dtype) != values)
            if bad_i.size:
                raise IngestError(
                    f"{where}: {field}: value {values[bad_i[0]]} does not fit {leaf.dtype}"
                )
        return out.reshape((t, *leaf.shape))

    def _instruction(self, record: Record, steps: Dict[str, Any], where: str) -> Optional[str]:
        """The first non-empty instruction (whitespace stripped) under the keys tried in
        order (DROID-style episodes keep theirs in ``language_instruction_2``); the key used
        is counted in ``metadata["instruction_keys_used"]``."""
        candidates: List[Tuple[str, Any]] = []
        keys = self._keys
        for key in keys:
            if key in steps:
                candidates.append((key, steps[key]))
            elif key in record.features:
                candidates.append((key, record.features[key]))
        if not keys:
            for k in _EPISODE_INSTRUCTION_KEYS:
                if k in record.features:
                    candidates.append((k, record.features[k]))
                    break
        for key, raw in candidates:
            items = raw if isinstance(raw, list) else [raw]
            texts: List[bytes] = []
            for f in items:
                if f.kind == "bytes_list":
                    texts.extend(f.values())
            decoded = []
            for b in texts:
                try:
                    decoded.append(b.decode("utf-8").strip())
                except UnicodeDecodeError:
                    raise IngestError(
                        f"{where}: field {key!r}: instruction is not UTF-8 text"
                    ) from None
            nonempty = [s for s in decoded if s]
            if nonempty:
                if len(set(nonempty)) > 1:
                    self.metadata["instruction_varies_episodes"] += 1
                used = self.metadata["instruction_keys_used"]
                used[key] = used.get(key, 0) + 1
                return nonempty[0]
        return None

    @guard_episodes
    def episodes(self) -> Iterator[SourceEpisode]:
        """Yields the episodes, shard by shard, record by record."""
        episode = self._first_episode
        for path, expected in self._files:
            self.reading = path
            count = 0
            for data in read_records(path, verify_crc=self._verify_crc):
                if self._max is not None and episode >= self._max:
                    return
                where = f"{path}: record {count} (episode {episode})"
                record = self._parse(data, path, count, episode)
                steps = self._step_features(record)
                t = self._num_steps(record, steps, path, count, episode)
                if t <= 0:
                    # Nothing to sample from: skipped and counted, not a reason to fail.
                    empty = self.metadata["empty_episodes_skipped"]
                    empty.append(episode)
                    self.skipped["(episodes with 0 steps)"] = (
                        f"{len(empty)} skipped (source episodes {_ranges(empty)})"
                    )
                    count += 1
                    episode += 1
                    continue
                arrays = {}
                for leaf in self._leaves:
                    if leaf.key not in steps:
                        raise IngestError(
                            f"{where}: missing field 'steps/{leaf.key}' (declared in features.json)"
                        )
                    arrays[leaf.name] = self._decode(leaf, steps[leaf.key], t, where)
                instruction = self._instruction(record, steps, where)
                if self._task_from == "dataset":
                    task = self._default_task
                else:
                    task = instruction or self._default_task
                yield SourceEpisode(
                    task=task, instruction=instruction, data=arrays, source_index=episode
                )
                count += 1
                episode += 1
            if expected is not None and count != expected:
                raise IngestError(
                    f"{path}: {count} records, but dataset_info.json lists {expected} for this "
                    "shard (field splits.shardLengths)"
                )

    # -- units of a parallel ingest (tempsample_rs.ingest.parts) ---------------------------

    def units(self) -> List[Tuple[str, int]]:
        """The TFRecord files this reader reads, in order, with their sizes in bytes."""
        out = []
        for path, _ in self._unit_files():
            try:
                out.append((path.name, path.stat().st_size))
            except OSError as exc:
                raise IngestError(f"{path}: cannot stat: {exc.strerror}") from None
        return out

    def _unit_files(self) -> List[Tuple[Path, Optional[int]]]:
        if self._max is None:
            return list(self._files)
        # With a limit, the files that hold the first max_episodes records: this needs the
        # per-file record counts of dataset_info.json.
        out, total = [], 0
        for path, n in self._files:
            if total >= self._max:
                break
            if n is None:
                raise IngestError(
                    f"{self.path}: --max-episodes with --workers needs the record count of "
                    f"every file (dataset_info.json splits.shardLengths); {path.name} has none"
                )
            out.append((path, n))
            total += n
        return out

    def unit_reader(self, items: Sequence[int], index: int, count: int) -> RLDSReader:
        """A copy reading only the files ``items`` (positions in :meth:`units`), which form
        unit ``index`` of ``count``. Source episode numbers continue the whole dataset's when
        every earlier file's record count is known, else they count from 0 in the unit
        (``unit["numbering"] == "local"``; assemble renumbers them)."""
        files = self._unit_files()
        out = copy.copy(self)
        out._files = [files[i] for i in items]
        out.metadata = copy.deepcopy(self.metadata)
        before = [n for _, n in files[: min(items)]] if items else []
        known = all(n is not None for n in before)
        out._first_episode = sum(n for n in before if n is not None) if known else 0
        if self._max is not None:
            out.num_episodes = max(
                0, min(self._max - out._first_episode, sum(n or 0 for _, n in out._files))
            )
        elif all(n is not None for _, n in out._files):
            out.num_episodes = sum(n or 0 for _, n in out._files)
        else:
            out.num_episodes = None
        out.unit = {
            "index": int(index),
            "count": int(count),
            "keys": [files[i][0].name for i in items],
            "numbering": "source" if known else "local",
            "additive": [
                "instruction_varies_episodes",
                "instruction_keys_used",
                "empty_episodes_skipped",
            ],
        }
        return out

    def __repr__(self) -> str:
        return (
            f"RLDSReader({str(self.path)!r}, name={self.name!r}, files={len(self._files)}, "
            f"episodes={self.num_episodes})"
        )


def open_reader(path: str, name: Optional[str], args: argparse.Namespace) -> RLDSReader:
    """The reader ``tempsample ingest`` uses for one ``rlds`` source."""
    return RLDSReader(
        path,
        name,
        split=getattr(args, "split", None),
        task=getattr(args, "task", None),
        instruction_key=getattr(args, "instruction_key", None),
        task_from=getattr(args, "task_from", None) or "instruction",
        max_episodes=getattr(args, "max_episodes", None),
        verify_crc=not getattr(args, "no_crc_check", False),
        strict=bool(getattr(args, "strict", False)),
        allow_partial=bool(getattr(args, "allow_partial", False)),
    )


def run(args: argparse.Namespace) -> int:
    """``tempsample ingest rlds``: returns the exit status."""
    return run_cli(args, "rlds", open_reader)


def add_parser(subparsers: Any) -> None:
    """Registers ``ingest rlds``."""
    p = subparsers.add_parser(
        "rlds",
        help="TFDS/RLDS datasets (Open-X TFRecord shards), without TensorFlow",
        description="Import TFDS/RLDS episode datasets (TFRecord shards of tf.train.Example "
        "or SequenceExample, with dataset_info.json / features.json) into one store. Numeric "
        "step features are imported; images and text are listed and skipped. Task names "
        "become '<dataset>/<language instruction>'.",
    )
    add_common_arguments(p, "TFDS/RLDS")
    p.add_argument("--split", default=None, help="split to read (default: train; 'all')")
    p.add_argument(
        "--instruction-key",
        default=None,
        help="step key of the language instruction (default: the first non-empty of "
        + ", ".join(INSTRUCTION_KEYS)
        + ", tried in this order; whitespace is stripped)",
    )
    p.add_argument(
        "--task-from",
        choices=["instruction", "dataset"],
        default="instruction",
        help="one task per instruction (default) or per dataset",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="refuse step features of a type, dtype or encoding that would be skipped "
        "(default: skip them and list them in the report)",
    )
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help="read a split with missing, extra or duplicated shard files (default: refuse "
        "it); what is missing is printed and kept in sources.json",
    )
    p.add_argument(
        "--no-crc-check",
        action="store_true",
        help="skip TFRecord CRC checks (UNSAFE: a flipped bit in a payload then ingests "
        "silently as a wrong value; only for files known to be intact)",
    )
    p.set_defaults(func=run)
