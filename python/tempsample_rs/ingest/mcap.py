"""MCAP robot logs -> a tempsample store (``tempsample ingest mcap``).

One MCAP file is one episode. Each store feature is read from one or more topics, every topic's
messages are resampled onto a fixed control clock (the latest message at or before each tick) and
the pieces are concatenated, so a robot that logs joint states at 500 Hz, poses at 30 Hz and
commands at 10 Hz becomes one aligned ``[T, ...]`` array per feature at, say, 20 Hz. The task of
an episode comes from a metadata record (or the ``task`` argument / ``--task`` flag).

Message encodings: ``json`` channels (any schema) and ROS 2 ``cdr`` channels with a ``ros2msg``
schema (``sensor_msgs/msg/JointState``, ``geometry_msgs/msg/PoseStamped`` and any other message
the ``mcap-ros2-support`` dynamic decoder parses), which is how ROS 2 bags are stored as MCAP.

The clock
---------
Episode span: from the latest first-message time over the mapped topics (every topic has a value
at the first tick) to the earliest last-message time. Ticks are ``start + k / hz`` (integer
nanoseconds). A topic whose messages are further apart than ``max_gap`` seconds inside the span is
an error naming the file, the topic and the time (``max_gap`` = ``inf`` turns the check off), so a
dropped sensor is never silently held for seconds.

Mapping files (``--config mapping.json``)
-----------------------------------------
::

    {
      "hz": 20,                 # control clock (default 20; --hz overrides)
      "max_gap": 0.25,          # seconds (default 0.25; --max-gap overrides)
      "task": {"metadata": "episode", "key": "task"},   # or a constant string
      "instruction": {"metadata": "episode", "key": "instruction"},  # optional
      "features": {
        "observation.state": {
          "dtype": "float32",
          "sources": [
            {"topic": "/joint_states", "fields": ["position[0:7]", "velocity[0:7]"]},
            {"topic": "/ee_pose", "fields": ["pose.position", "pose.orientation"],
             "stamp": "header"}
          ]
        },
        "action": {"topic": "/cmd", "fields": ["delta_pos", "gripper"], "dtype": "float32"}
      }
    }

- A feature has ``dtype`` (a store dtype, default ``float32``), optional ``shape`` (the per-frame
  shape to reshape the concatenated values to; default ``[D]``) and either ``sources`` (a list) or
  one source's keys inline (``topic``, ``fields``).
- A source is ``topic``, ``fields`` (default: the whole message) and ``stamp``: ``log_time``
  (default), ``publish_time`` or ``header`` (the message's ``header.stamp``, ROS style).
- A field path is dot-separated names with optional ``[i]`` or ``[start:stop]`` selectors:
  ``position[0:7]``, ``pose.position.x``, ``data``. Whatever it reaches (a number, an array, a
  JSON object, a ROS message) is flattened in order (ROS messages in field-definition order, e.g.
  a quaternion as x, y, z, w), and the pieces of all fields and sources are concatenated.
- ``task`` / ``instruction``: ``{"metadata": NAME, "key": KEY}`` reads a key of the file's
  metadata record NAME; a plain string is a constant.

The built-in mappings (``--config sim`` is the default; ``--config sim-topics``) match what
``tempsample sim record`` writes: ``sim`` takes ``observation.state`` from ``/observation/state``
and ``action`` from ``/action``; ``sim-topics`` assembles ``observation.state`` from the raw topics
instead (arm and finger joints from the ROS 2 CDR ``/joint_states_cdr`` channel, TCP pose, cube and
puck poses, button and drawer joints; 32 values) for policies that see only what a real robot logs.

Files without a summary section (a recorder that was killed, or one that never writes it) are read
record by record; a complete one ingests normally, a truncated one is an error.

Errors: a file that cannot be read (corrupt, truncated, missing topic, gap, undecodable message)
raises :class:`~tempsample_rs.errors.IngestError` naming the file; :func:`ingest_mcap` skips it and
reports it in the summary unless ``strict``. A bad mapping raises :class:`MappingConfigError`.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from tempsample_rs.errors import IngestError, SchemaError
from tempsample_rs.extras import require
from tempsample_rs.jsonfile import read_json
from tempsample_rs.store import DTYPES

__all__ = [
    "BUILTIN_MAPPINGS",
    "MappingConfigError",
    "IngestSummary",
    "load_mapping",
    "read_mcap_episode",
    "find_mcap_files",
    "ingest_mcap",
    "add_parser",
]

PathLike = Union[str, "os.PathLike[str]"]

_STAMPS = ("log_time", "publish_time", "header")

#: Mappings selectable by name with ``--config NAME``.
BUILTIN_MAPPINGS: Dict[str, Dict[str, Any]] = {
    "sim": {
        "hz": 20.0,
        "max_gap": 0.25,
        "task": {"metadata": "episode", "key": "task"},
        "instruction": {"metadata": "episode", "key": "instruction"},
        "features": {
            "observation.state": {
                "dtype": "float32",
                "sources": [{"topic": "/observation/state", "fields": ["data"]}],
            },
            "action": {
                "dtype": "float32",
                "sources": [{"topic": "/action", "fields": ["delta_pos", "gripper"]}],
            },
        },
    },
    "sim-topics": {
        "hz": 20.0,
        "max_gap": 0.25,
        "task": {"metadata": "episode", "key": "task"},
        "instruction": {"metadata": "episode", "key": "instruction"},
        "features": {
            "observation.state": {
                "dtype": "float32",
                "sources": [
                    # The CDR copy, as a ROS 2 robot would log it; stamped in the header.
                    {"topic": "/joint_states_cdr", "fields": ["position"], "stamp": "header"},
                    {"topic": "/tcp_pose", "fields": ["position", "orientation"]},
                    {
                        "topic": "/objects",
                        "fields": ["cube", "puck", "button_joint", "drawer_joint"],
                    },
                ],
            },
            "action": {
                "dtype": "float32",
                "sources": [{"topic": "/action", "fields": ["delta_pos", "gripper"]}],
            },
        },
    },
}


class MappingConfigError(IngestError, ValueError):
    """A mapping (``--config``) that is malformed: the message names the key and what is wrong."""


# -- mapping --------------------------------------------------------------------------------------

_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\]]*\])*)$")
_SEL = re.compile(r"\[([^\]]*)\]")


@dataclass(frozen=True)
class _Source:
    topic: str
    fields: Tuple[Tuple[str, Tuple[Tuple[str, Any], ...]], ...]  # (text, compiled ops)
    stamp: str


@dataclass(frozen=True)
class _Feature:
    name: str
    dtype: str
    shape: Optional[Tuple[int, ...]]
    sources: Tuple[_Source, ...]


@dataclass(frozen=True)
class _Mapping:
    hz: float
    max_gap: float
    task: Any  # str constant or (metadata name, key) or None
    instruction: Any
    features: Tuple[_Feature, ...]

    @property
    def topics(self) -> List[str]:
        return sorted({s.topic for f in self.features for s in f.sources})


def _compile_path(text: str, where: str) -> Tuple[Tuple[str, Any], ...]:
    """``a.b[0:7].c`` -> (("key", "a"), ("key", "b"), ("slice", slice(0, 7)), ("key", "c"))."""
    if not isinstance(text, str) or not text:
        raise MappingConfigError(f"{where}: a field path must be a non-empty string, got {text!r}")
    ops: List[Tuple[str, Any]] = []
    for part in text.split("."):
        m = _PART.match(part)
        if not m:
            raise MappingConfigError(
                f"{where}: cannot parse field path {text!r} at {part!r}; expected names with "
                "optional [i] or [start:stop] selectors, e.g. 'position[0:7]' or 'pose.position.x'"
            )
        ops.append(("key", m.group(1)))
        for sel in _SEL.findall(m.group(2)):
            try:
                if ":" in sel:
                    a, b = sel.split(":", 1)
                    ops.append(("slice", slice(int(a) if a else None, int(b) if b else None)))
                else:
                    ops.append(("index", int(sel)))
            except ValueError:
                raise MappingConfigError(
                    f"{where}: bad selector [{sel}] in {text!r}; use [i] or [start:stop] integers"
                ) from None
    return tuple(ops)


def _meta_ref(value: Any, where: str, required: bool) -> Any:
    if value is None:
        if required:
            raise MappingConfigError(
                f"{where} is missing: give a task name or {{'metadata': NAME, 'key': KEY}}"
            )
        return None
    if isinstance(value, str):
        return value
    if isinstance(value, Mapping) and set(value) == {"metadata", "key"}:
        name, key = value["metadata"], value["key"]
        if isinstance(name, str) and isinstance(key, str):
            return (name, key)
    raise MappingConfigError(
        f"{where} must be a string or {{'metadata': NAME, 'key': KEY}}, got {value!r}"
    )


def _parse_mapping(raw: Any, origin: str) -> _Mapping:
    if not isinstance(raw, Mapping):
        raise MappingConfigError(f"{origin}: the mapping must be a JSON object, got {raw!r}")
    known = {"hz", "max_gap", "task", "instruction", "features"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise MappingConfigError(
            f"{origin}: unknown key(s) {unknown}; expected some of {sorted(known)}"
        )
    hz = raw.get("hz", 20.0)
    if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not (0 < hz < math.inf):
        raise MappingConfigError(f"{origin}: 'hz' must be a number > 0, got {hz!r}")
    gap = raw.get("max_gap", 0.25)
    if isinstance(gap, bool) or not isinstance(gap, (int, float)) or not gap > 0:
        raise MappingConfigError(f"{origin}: 'max_gap' must be a number > 0 (or inf), got {gap!r}")
    feats = raw.get("features")
    if not isinstance(feats, Mapping) or not feats:
        raise MappingConfigError(
            f"{origin}: 'features' must be a non-empty object of feature name -> "
            "{'topic': ..., 'fields': [...], 'dtype': ...}"
        )
    features: List[_Feature] = []
    for name, spec in feats.items():
        where = f"{origin}: features[{name!r}]"
        if not isinstance(spec, Mapping):
            raise MappingConfigError(f"{where} must be an object, got {spec!r}")
        allowed = {"dtype", "shape", "sources", "topic", "fields", "stamp"}
        bad = sorted(set(spec) - allowed)
        if bad:
            raise MappingConfigError(f"{where}: unknown key(s) {bad}; allowed {sorted(allowed)}")
        dtype = spec.get("dtype", "float32")
        if dtype not in DTYPES:
            raise MappingConfigError(f"{where}: dtype {dtype!r} is not one of {list(DTYPES)}")
        shape = spec.get("shape")
        if shape is not None:
            if not isinstance(shape, list) or not all(
                isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape
            ):
                raise MappingConfigError(
                    f"{where}: shape must be a list of positive ints, got {shape!r}"
                )
            shape = tuple(shape)
        if "sources" in spec:
            if "topic" in spec or "fields" in spec or "stamp" in spec:
                raise MappingConfigError(
                    f"{where}: give either 'sources' or an inline 'topic'/'fields', not both"
                )
            srcs = spec["sources"]
            if not isinstance(srcs, list) or not srcs:
                raise MappingConfigError(f"{where}: 'sources' must be a non-empty list")
        elif "topic" in spec:
            srcs = [{k: spec[k] for k in ("topic", "fields", "stamp") if k in spec}]
        else:
            raise MappingConfigError(f"{where}: needs 'topic' (and 'fields') or 'sources'")
        sources: List[_Source] = []
        for i, src in enumerate(srcs):
            sw = f"{where}.sources[{i}]"
            if not isinstance(src, Mapping):
                raise MappingConfigError(f"{sw} must be an object, got {src!r}")
            bad = sorted(set(src) - {"topic", "fields", "stamp"})
            if bad:
                raise MappingConfigError(f"{sw}: unknown key(s) {bad}")
            topic = src.get("topic")
            if not isinstance(topic, str) or not topic:
                raise MappingConfigError(f"{sw}: 'topic' must be a non-empty string, got {topic!r}")
            fields = src.get("fields")
            if fields is None:
                compiled: Tuple[Tuple[str, Any], ...] = (("", ()),)
            else:
                if isinstance(fields, str):
                    fields = [fields]
                if not isinstance(fields, list) or not fields:
                    raise MappingConfigError(f"{sw}: 'fields' must be a non-empty list of paths")
                compiled = tuple((f, _compile_path(f, sw)) for f in fields)
            stamp = src.get("stamp", "log_time")
            if stamp not in _STAMPS:
                raise MappingConfigError(f"{sw}: stamp {stamp!r} is not one of {list(_STAMPS)}")
            sources.append(_Source(topic, compiled, stamp))
        features.append(_Feature(str(name), dtype, shape, tuple(sources)))
    return _Mapping(
        hz=float(hz),
        max_gap=float(gap),
        task=_meta_ref(raw.get("task"), f"{origin}: 'task'", required=False),
        instruction=_meta_ref(raw.get("instruction"), f"{origin}: 'instruction'", required=False),
        features=tuple(features),
    )


def load_mapping(config: Union[None, str, PathLike, Mapping[str, Any]] = None) -> Dict[str, Any]:
    """The mapping as a dict: a built-in name (``sim``, ``sim-topics``), a JSON file, or a dict.

    The result is validated (raises :class:`MappingConfigError` naming the bad key).
    """
    if config is None:
        raw: Any = copy.deepcopy(BUILTIN_MAPPINGS["sim"])
        origin = "mapping 'sim'"
    elif isinstance(config, Mapping):
        raw, origin = copy.deepcopy(dict(config)), "mapping"
    elif isinstance(config, str) and config in BUILTIN_MAPPINGS:
        raw, origin = copy.deepcopy(BUILTIN_MAPPINGS[config]), f"mapping {config!r}"
    else:
        path = os.fspath(config)
        origin = path
        try:
            raw = read_json(path, MappingConfigError)
        except FileNotFoundError:
            raise MappingConfigError(
                f"mapping file {path} does not exist (built-in mappings: "
                f"{', '.join(BUILTIN_MAPPINGS)})"
            ) from None
    _parse_mapping(raw, origin)
    return raw


# -- decoding -------------------------------------------------------------------------------------


def _decoder_factories() -> List[Any]:
    DecoderFactory = require("mcap.decoder", "reading MCAP logs").DecoderFactory

    class _JsonDecoderFactory(DecoderFactory):
        def decoder_for(self, message_encoding: str, schema: Any) -> Optional[Callable]:
            return json.loads if message_encoding == "json" else None

    factories: List[Any] = [_JsonDecoderFactory()]
    try:
        from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
    except ImportError:  # pragma: no cover - optional dependency
        pass
    else:
        factories.append(Ros2DecoderFactory())
    return factories


def _get(obj: Any, key: str) -> Any:
    if isinstance(obj, Mapping):
        return obj[key]
    if key.startswith("_") or not hasattr(obj, "__slots__") or key not in obj.__slots__:
        raise KeyError(key)
    return getattr(obj, key)


def _keys(obj: Any) -> List[str]:
    if isinstance(obj, Mapping):
        return list(obj)
    return list(getattr(obj, "__slots__", []))


def _resolve(msg: Any, ops: Tuple[Tuple[str, Any], ...]) -> Any:
    value = msg
    for kind, arg in ops:
        if kind == "key":
            value = _get(value, arg)
        elif kind == "index":
            value = value[arg]
        else:
            value = list(value)[arg]
    return value


def _flatten(value: Any, out: List[float]) -> None:
    if isinstance(value, (bool, int, float, np.number, np.bool_)):
        out.append(value)
    elif isinstance(value, (list, tuple)):
        for v in value:
            _flatten(v, out)
    elif isinstance(value, np.ndarray):
        out.extend(value.reshape(-1).tolist())
    elif isinstance(value, (bytes, bytearray, memoryview)):
        out.extend(bytes(value))  # uint8[] fields of ROS messages
    elif isinstance(value, Mapping):
        for v in value.values():
            _flatten(v, out)
    elif hasattr(value, "__slots__"):
        for k in value.__slots__:
            _flatten(getattr(value, k), out)
    else:
        raise TypeError(f"a {type(value).__name__} ({value!r:.40}) is not numeric")


def _stamp_ns(msg: Any) -> int:
    stamp = _get(_get(msg, "header"), "stamp")
    return int(_get(stamp, "sec")) * 1_000_000_000 + int(_get(stamp, "nanosec"))


# -- one file -------------------------------------------------------------------------------------

#: The latest time accepted (int64 nanoseconds: year 2262).
MAX_TIME_NS = (1 << 63) - 1
#: The most frames one file may resample to (about 6 days at 20 Hz): a time jump in a log
#: must not lay out a clock of billions of ticks.
MAX_EPISODE_FRAMES = 10_000_000


def _check_gap(
    path: str, topic: str, used: np.ndarray, start: int, gap_ns: float, max_gap: float
) -> None:
    gaps = np.diff(used)
    if gaps.size and gaps.max() > gap_ns:
        k = int(np.argmax(gaps))
        raise IngestError(
            f"{path}: topic {topic} has a gap of {gaps[k] / 1e9:.3f} s after "
            f"t = {(int(used[k]) - start) / 1e9:.3f} s (log time {int(used[k])} ns); the "
            f"bound is --max-gap {max_gap:g} s"
        )


def _meta_value(ref: Any, metadata: Dict[str, Dict[str, str]]) -> Optional[str]:
    if ref is None or isinstance(ref, str):
        return ref
    name, key = ref
    return metadata.get(name, {}).get(key)


def _read_raw(
    path: str, topics: Sequence[str], verify_crc: bool = True
) -> Tuple[Dict[str, Dict[str, str]], Dict, Dict]:
    """Metadata records, per-topic decoded messages with times, and the file's channels."""
    make_reader = require("mcap.reader", "reading MCAP logs").make_reader

    from tempsample_rs.ingest.mcap_limits import check_mcap_record_sizes

    # Length fields are checked before the mcap reader allocates what they claim, compressed
    # chunks are decompressed with a bound and CRCs are checked (unless verify_crc is off); a
    # file cut short is left to the reader, whose EndOfFile the caller reports as truncated.
    framing = check_mcap_record_sizes(path, allow_truncated=True, validate_crcs=verify_crc)

    metadata: Dict[str, Dict[str, str]] = {}
    msgs: Dict[str, List[Tuple[int, int, Any]]] = {t: [] for t in topics}
    channels: Dict[str, str] = {}
    with open(path, "rb") as f:
        if not framing["footer"] and not framing["truncated_inside_record"]:
            # A recorder killed between records leaves no Footer (so no summary): every
            # record it wrote is whole, read them in order.
            return _read_stream(f, topics, path, complete=False)
        reader = make_reader(f, decoder_factories=_decoder_factories())
        summary = reader.get_summary()
        if summary is None:
            # No summary section: an unfinished recording, or a writer that skips it. Read the
            # records in order; a file cut short ends in an EndOfFile error (reported by the
            # caller as truncated), a complete one reads like any other.
            f.seek(0)
            return _read_stream(f, topics, path)
        for ch in summary.channels.values():
            channels[ch.topic] = ch.message_encoding
        missing = [t for t in topics if t not in channels]
        if missing:
            raise IngestError(
                f"{path}: topic(s) {missing} not in the file; it has {sorted(channels)}"
            )
        for record in reader.iter_metadata():
            metadata[record.name] = dict(record.metadata)
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=list(topics), log_time_order=True
        ):
            msgs[channel.topic].append((message.log_time, message.publish_time, decoded))
    return metadata, msgs, channels


def _read_stream(
    f: Any, topics: Sequence[str], path: str, complete: bool = True
) -> Tuple[Dict, Dict, Dict]:
    """Reads records in file order. ``complete=False``: the file ends without a Footer at a
    record boundary (checked by the caller), so the end of the file ends the reading."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    factories = _decoder_factories()
    schemas: Dict[int, Any] = {}
    by_id: Dict[int, Any] = {}
    decoders: Dict[int, Callable] = {}
    metadata: Dict[str, Dict[str, str]] = {}
    msgs: Dict[str, List[Tuple[int, int, Any]]] = {t: [] for t in topics}
    records = StreamReader(f, validate_crcs=True).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            break
        except EndOfFile:
            if complete:
                raise
            break
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            by_id[record.id] = record
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            ch = by_id.get(record.channel_id)
            if ch is None or ch.topic not in msgs:
                continue
            decode = decoders.get(ch.id)
            if decode is None:
                schema = schemas.get(ch.schema_id)
                for factory in factories:
                    decode = factory.decoder_for(ch.message_encoding, schema)
                    if decode is not None:
                        break
                if decode is None:
                    raise IngestError(
                        f"{path}: topic {ch.topic}: no decoder for message encoding "
                        f"{ch.message_encoding!r} (supported: json, and cdr with a ros2msg schema)"
                    )
                decoders[ch.id] = decode
            msgs[ch.topic].append((record.log_time, record.publish_time, decode(record.data)))
    channels = {ch.topic: ch.message_encoding for ch in by_id.values()}
    missing = [t for t in topics if t not in channels]
    if missing:
        raise IngestError(f"{path}: topic(s) {missing} not in the file; it has {sorted(channels)}")
    return metadata, msgs, channels


def read_mcap_episode(
    path: PathLike,
    mapping: Union[None, str, PathLike, Mapping[str, Any]] = None,
    *,
    hz: Optional[float] = None,
    max_gap: Optional[float] = None,
    task: Optional[str] = None,
    verify_crc: bool = True,
) -> Dict[str, Any]:
    """Read one MCAP file into resampled feature arrays.

    Args:
        path: the MCAP file.
        mapping: built-in mapping name, JSON mapping file, or mapping dict (default ``sim``).
        hz, max_gap: override the mapping's control clock (Hz) and gap bound (seconds).
        task: task name (overrides the mapping's ``task``).
        verify_crc: check chunk and data-section CRCs (default). Off is unsafe: a flipped
            bit then ingests silently as a wrong value.

    Returns:
        ``{"task", "instruction", "metadata", "timestamp" [T] float64 (s from the first tick),
        "tick_ns" [T] int64, "features": {name: array [T, ...]}}``.

    Raises:
        IngestError: unreadable file, missing topic or field, gap over ``max_gap``, no task.
        MappingConfigError: a malformed mapping.
    """
    raw = load_mapping(mapping)
    if hz is not None:
        raw["hz"] = hz
    if max_gap is not None:
        raw["max_gap"] = max_gap
    m = _parse_mapping(raw, "mapping")
    return _read_episode(os.fspath(path), m, task, verify_crc)


def _read_episode(
    path: str, m: _Mapping, task: Optional[str], verify_crc: bool = True
) -> Dict[str, Any]:
    try:
        metadata, msgs, _channels = _read_raw(path, m.topics, verify_crc)
    except IngestError:
        raise
    except FileNotFoundError:
        raise IngestError(f"{path}: no such file") from None
    except Exception as exc:  # the mcap reader, zstd/lz4 and the decoders raise many types
        if type(exc).__name__ == "DecoderNotFoundError":
            raise IngestError(
                f"{path}: {exc}; supported: json, and cdr with a ros2msg schema"
            ) from exc
        raise IngestError(
            f"{path}: cannot read the MCAP file ({type(exc).__name__}: {exc}); it is corrupt, "
            "truncated or not an MCAP file"
        ) from exc
    task_name = task if task is not None else _meta_value(m.task, metadata)
    if not task_name:
        raise IngestError(
            f"{path}: no task: the mapping's task {m.task!r} is not in the file's metadata "
            f"{sorted(metadata)}; pass --task NAME"
        )
    instruction = _meta_value(m.instruction, metadata)

    # Per source: sorted times and a [N, D] value array.
    series: List[Tuple[_Feature, _Source, np.ndarray, np.ndarray]] = []
    for feat in m.features:
        for src in feat.sources:
            items = msgs[src.topic]
            if not items:
                raise IngestError(f"{path}: topic {src.topic} has no messages")
            times = np.empty(len(items), dtype=np.int64)
            rows: List[List[float]] = []
            for i, (log_time, publish_time, decoded) in enumerate(items):
                where = "header.stamp"
                try:
                    if src.stamp == "log_time":
                        stamp = log_time
                    elif src.stamp == "publish_time":
                        stamp = publish_time
                    else:
                        stamp = _stamp_ns(decoded)
                    if not 0 <= stamp <= MAX_TIME_NS:
                        raise IngestError(
                            f"{path}: topic {src.topic}, message {i}: {src.stamp} time "
                            f"{stamp} ns is outside [0, {MAX_TIME_NS}] (a corrupt clock?)"
                        )
                    times[i] = stamp
                    row: List[float] = []
                    for text, ops in src.fields:
                        where = text
                        _flatten(_resolve(decoded, ops) if ops else decoded, row)
                except (KeyError, IndexError, TypeError, AttributeError) as exc:
                    raise IngestError(
                        f"{path}: topic {src.topic}, message {i} (log time {log_time} ns): "
                        f"field {where!r} cannot be read ({type(exc).__name__}: {exc}); the "
                        f"message has fields {_keys(decoded)}"
                    ) from None
                if rows and len(row) != len(rows[0]):
                    raise IngestError(
                        f"{path}: topic {src.topic}, message {i}: fields "
                        f"{[t for t, _ in src.fields]} hold {len(row)} values, earlier "
                        f"messages {len(rows[0])}"
                    )
                rows.append(row)
            order = np.argsort(times, kind="stable")
            times = times[order]
            values = np.asarray(rows, dtype=np.float64 if feat.dtype != "bool" else bool)[order]
            series.append((feat, src, times, values))

    start = max(int(t[0]) for _, _, t, _ in series)
    end = min(int(t[-1]) for _, _, t, _ in series)
    if end < start:
        raise IngestError(
            f"{path}: the mapped topics do not overlap in time (latest first message at "
            f"{start} ns, earliest last message at {end} ns)"
        )
    period = 1e9 / m.hz
    gap_ns = m.max_gap * 1e9
    if math.isfinite(gap_ns):
        # Before the clock is laid out: a time jump inside the span is a gap, named as one.
        for _feat, src, times, _values in series:
            lo = max(int(np.searchsorted(times, start, side="right")) - 1, 0)
            hi = int(np.searchsorted(times, end, side="right"))
            _check_gap(path, src.topic, times[lo:hi], start, gap_ns, m.max_gap)
    n = int(math.floor((end - start) / period + 1e-6)) + 1
    if n > MAX_EPISODE_FRAMES:
        raise IngestError(
            f"{path}: the mapped topics span {(end - start) / 1e9:.6g} s, {n} frames at "
            f"{m.hz:g} Hz: more than the {MAX_EPISODE_FRAMES} frames an episode may hold "
            "(a time jump in the log? bound it with --max-gap)"
        )
    ticks = start + np.round(np.arange(n) * period).astype(np.int64)
    pieces: Dict[str, List[np.ndarray]] = {f.name: [] for f in m.features}
    for feat, src, times, values in series:
        idx = np.searchsorted(times, ticks, side="right") - 1
        if math.isfinite(gap_ns):
            # How long each tick holds its message's value: the last message can sit far
            # before the last tick (the next one falls after the clock ends).
            held = ticks - times[idx]
            k = int(np.argmax(held))
            if held[k] > gap_ns:
                raise IngestError(
                    f"{path}: topic {src.topic} has a gap: its message at t = "
                    f"{(int(times[idx[k]]) - start) / 1e9:.3f} s (log time {int(times[idx[k]])} "
                    f"ns) is held for {held[k] / 1e9:.3f} s, to the tick at "
                    f"t = {(int(ticks[k]) - start) / 1e9:.3f} s; the bound is --max-gap "
                    f"{m.max_gap:g} s"
                )
        pieces[feat.name].append(values[idx])
    features: Dict[str, np.ndarray] = {}
    for feat in m.features:
        arr = np.concatenate(pieces[feat.name], axis=1)
        if feat.shape is not None:
            if int(np.prod(feat.shape)) != arr.shape[1]:
                raise IngestError(
                    f"{path}: feature {feat.name!r} has {arr.shape[1]} values per frame, which "
                    f"does not fit the mapping's shape {list(feat.shape)}"
                )
            arr = arr.reshape(n, *feat.shape)
        features[feat.name] = np.ascontiguousarray(arr.astype(feat.dtype))
    return {
        "task": str(task_name),
        "instruction": instruction,
        "metadata": metadata,
        "timestamp": (ticks - start) / 1e9,
        "tick_ns": ticks,
        "features": features,
    }


# -- many files -----------------------------------------------------------------------------------


@dataclass
class IngestSummary:
    """What :func:`ingest_mcap` did."""

    store: str
    files: int = 0
    episodes: int = 0
    frames: int = 0
    tasks: Dict[str, int] = field(default_factory=dict)  # task -> episodes
    skipped: List[Tuple[str, str]] = field(default_factory=list)  # (path, reason)
    seconds: float = 0.0

    def format(self) -> str:
        lines = [
            f"ingested {self.episodes} of {self.files} files ({self.frames} frames, "
            f"{len(self.tasks)} tasks) into {self.store} in {self.seconds:.1f} s"
        ]
        for task, count in self.tasks.items():
            lines.append(f"  {task}: {count} episodes")
        if self.skipped:
            lines.append(f"skipped {len(self.skipped)} file(s):")
            lines += [f"  {reason}" for _path, reason in self.skipped]
        return "\n".join(lines)


def find_mcap_files(inputs: Iterable[PathLike]) -> List[str]:
    """``*.mcap`` files under the given directories (recursively, sorted) and the given files."""
    out: List[str] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            out += sorted(str(q) for q in p.rglob("*.mcap") if q.is_file())
        elif p.exists():
            out.append(str(p))
        else:
            raise IngestError(f"{p}: no such file or directory")
    return out


def ingest_mcap(
    inputs: Union[PathLike, Sequence[PathLike]],
    out: PathLike,
    mapping: Union[None, str, PathLike, Mapping[str, Any]] = None,
    *,
    hz: Optional[float] = None,
    max_gap: Optional[float] = None,
    task: Optional[str] = None,
    strict: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    shard_bytes: Optional[int] = None,
    verify_crc: bool = True,
) -> IngestSummary:
    """Convert MCAP files (one episode each) into a new store at ``out``.

    Files are taken in sorted path order (episode ``i`` is the ``i``-th readable file); tasks get
    store indices in order of first appearance. A file that fails is skipped and listed in the
    summary (``strict=True``: the first failure raises and no store is left behind).

    Raises:
        IngestError: no input files, a failure under ``strict``, or no readable file at all.
        MappingConfigError: a malformed mapping.
        StoreError: the store cannot be written (e.g. ``out`` exists without ``overwrite``).
    """
    from tqdm.auto import tqdm

    from tempsample_rs.store import StoreWriter

    t0 = time.perf_counter()
    raw = load_mapping(mapping)
    if hz is not None:
        raw["hz"] = hz
    if max_gap is not None:
        raw["max_gap"] = max_gap
    m = _parse_mapping(raw, "mapping")
    paths = find_mcap_files([inputs] if isinstance(inputs, (str, os.PathLike)) else inputs)
    if not paths:
        raise IngestError(f"no .mcap files in {inputs}")
    summary = IngestSummary(store=os.fspath(out), files=len(paths))
    writer: Optional[StoreWriter] = None
    schema: Dict[str, Dict[str, Any]] = {}
    try:
        for path in tqdm(paths, desc="ingesting MCAP", unit="file", disable=not progress):
            try:
                ep = _read_episode(path, m, task, verify_crc)
                shapes = {k: list(v.shape[1:]) for k, v in ep["features"].items()}
                for k, spec in schema.items():
                    if shapes[k] != spec["shape"]:
                        raise IngestError(
                            f"{path}: feature {k!r} has shape {shapes[k]} per frame, "
                            f"earlier files {spec['shape']}"
                        )
            except IngestError as exc:
                if strict:
                    raise
                summary.skipped.append((path, str(exc)))
                continue
            if writer is None:
                # The schema comes from the first readable file (per-frame shapes of the mapping).
                schema = {
                    k: {"dtype": str(v.dtype), "shape": shapes[k]}
                    for k, v in ep["features"].items()
                }
                kwargs = {} if shard_bytes is None else {"shard_bytes": shard_bytes}
                writer = StoreWriter(out, schema, overwrite=overwrite, **kwargs)
            try:
                writer.add_episode(ep["task"], ep["features"], instruction=ep["instruction"])
            except SchemaError as exc:  # e.g. NaN in a message; nothing of the episode is written
                if strict:
                    raise IngestError(f"{path}: {exc}") from exc
                summary.skipped.append((path, f"{path}: {exc}"))
                continue
            summary.episodes += 1
            summary.frames += len(ep["timestamp"])
            summary.tasks[ep["task"]] = summary.tasks.get(ep["task"], 0) + 1
        if writer is None:
            reasons = "; ".join(r for _, r in summary.skipped[:3])
            raise IngestError(f"none of the {len(paths)} MCAP files could be read: {reasons}")
        writer.commit()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    summary.seconds = time.perf_counter() - t0
    return summary


# -- CLI ------------------------------------------------------------------------------------------


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Registers ``tempsample ingest mcap``."""
    p = subparsers.add_parser(
        "mcap",
        help="MCAP robot logs (JSON and ROS 2 CDR channels), one file per episode",
        description="Convert MCAP files (one episode each) into a store: topics and fields are "
        "mapped to features and resampled onto a fixed control clock. The mapping format is "
        "documented in the module tempsample_rs.ingest.mcap.",
    )
    p.add_argument("inputs", nargs="+", metavar="DIR_OR_FILE", help="MCAP files or directories")
    p.add_argument("--out", required=True, help="store directory to create")
    p.add_argument(
        "--config",
        default="sim",
        help="mapping: a JSON file or a built-in name (sim (default), sim-topics)",
    )
    p.add_argument("--hz", type=float, default=None, help="control clock (default: mapping, 20)")
    p.add_argument(
        "--max-gap",
        type=float,
        default=None,
        help="largest gap between messages of a topic, seconds (default: mapping, 0.25; inf: off)",
    )
    p.add_argument("--task", default=None, help="task name for every file (overrides metadata)")
    p.add_argument("--strict", action="store_true", help="stop at the first unreadable file")
    p.add_argument(
        "--no-crc-check",
        action="store_true",
        help="skip the chunk and data-section CRC checks (UNSAFE: a flipped bit in a file "
        "then ingests silently as a wrong value; only for files known to be intact)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing store at --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from tempsample_rs.ingest.combine import add_parallel_arguments

    add_parallel_arguments(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from tempsample_rs.ingest.combine import parse_slice

    unit_slice = parse_slice(getattr(args, "slice", None))
    if getattr(args, "workers", None) is not None or unit_slice is not None:
        from tempsample_rs.ingest.parts import ingest_mcap_parallel

        summary = ingest_mcap_parallel(
            args.inputs,
            args.out,
            args.config,
            workers=args.workers or 1,
            unit_slice=unit_slice,
            unit_bytes=max(1, int(args.unit_mib * 2**20)),
            parts_dir=args.parts_dir,
            keep_parts=args.keep_parts,
            hz=args.hz,
            max_gap=args.max_gap,
            task=args.task,
            strict=args.strict,
            overwrite=args.overwrite,
            progress=not args.quiet,
        )
        if summary is not None:  # None: one slice of a job array, no store yet
            print(summary.format())
        return 0
    summary = ingest_mcap(
        args.inputs,
        args.out,
        args.config,
        hz=args.hz,
        max_gap=args.max_gap,
        task=args.task,
        strict=args.strict,
        overwrite=args.overwrite,
        progress=not args.quiet,
        verify_crc=not args.no_crc_check,
    )
    from tempsample_rs.cli import cli_wording

    print(cli_wording(summary.format(), args))  # skip reasons name Python keywords
    return 0
