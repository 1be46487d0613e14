"""Remote stores: transports, a bounded shared local cache, and prefetch.

``Store.open("https://host/openx", cache_dir=..., cache_bytes=...)`` (also ``file://``, and
``s3://``, ``gs://``, ... through fsspec) lands here. What happens (``docs/remote.md``):

- At open, the small files (``manifest.json``, the episode table, ``stats.json``, the
  ``sources`` sidecars) are fetched into ``cache_dir/<store-id>/`` and the core opens that
  directory *lazily*: sampling and the episode table work before any shard is local.
- The unit of fetch and eviction is one shard file. A gather first makes the shards it
  touches resident: download to a temp file beside the final name, fsync, check the size and
  the xxh3-64 recorded in the manifest, then rename; a partial or corrupt download is never
  visible under the final name.
- The cache is bounded per store (``cache_bytes``): least-recently-used shards (file mtime,
  refreshed on use) are deleted when a new one would not fit; shards the current gather needs
  are never evicted. A gather needing more than ``cache_bytes`` raises.
- Processes on one machine share the cache: a per-shard ``flock`` makes the second process wait
  for the first's download and then find the file; eviction and "is it there, map it" run under
  one more ``flock``, so a shard is never deleted between the check and the map.
- Prefetch: a small thread pool downloads shards ahead of use (``prefetch``); the torch dataset
  submits the shards of its next batches. Prefetch changes timing only.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import http.client
import json
import os
import random
import threading
import time
import urllib.parse
import warnings
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any, Callable, Dict, Iterable, Iterator, List, Optional, Set, Tuple

import urllib3

from tempsample_rs import _core
from tempsample_rs.errors import InvalidArgumentError, RemoteStoreError
from tempsample_rs.jsonfile import open_regular

__all__ = [
    "CacheStats",
    "DEFAULT_CACHE_DIR",
    "RemoteCache",
    "default_cache_dir",
    "is_url",
    "open_cache",
]

#: Schemes served without fsspec.
BUILTIN_SCHEMES = ("http", "https", "file")
#: Where caches go without ``cache_dir`` (``$TEMPSAMPLE_CACHE_DIR``, else the XDG cache dir).
DEFAULT_CACHE_DIR = "~/.cache/tempsample_rs/stores"
#: Optional files fetched at open if the remote has them (no checksum in the manifest).
SIDECAR_FILES = ("sources.json", "source_episodes.npy")
_CACHE_META = ".tempsample-cache"
# Per URL, the store id this cache directory last opened (for offline opens).
_LATEST_DIR = ".latest"
_CHUNK = 1 << 20
_MAX_SMALL_FILE = 256 << 20
#: The slowest average rate (bytes/s) a download may keep after its first ``timeout`` seconds:
#: a server trickling a byte before each read timeout hits this deadline instead of holding a
#: fetch forever.
MIN_DOWNLOAD_RATE = 64 << 10


def _hex64(value: Any) -> int:
    """A manifest checksum: exactly 16 hex digits (``int(s, 16)`` alone accepts a sign,
    spaces and underscores)."""
    if not (
        isinstance(value, str)
        and len(value) == 16
        and all(c in "0123456789abcdefABCDEF" for c in value)
    ):
        raise ValueError(f"checksum {value!r} is not 16 hex digits")
    return int(value, 16)


def is_url(path: Any) -> bool:
    """Whether ``path`` is a URL (``scheme://...``) rather than a local path."""
    if not isinstance(path, str) or "://" not in path:
        return False
    scheme = path.split("://", 1)[0]
    return bool(scheme) and scheme.replace("+", "").replace("-", "").replace(".", "").isalnum()


def default_cache_dir() -> Path:
    env = os.environ.get("TEMPSAMPLE_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "tempsample_rs" / "stores"
    return Path(DEFAULT_CACHE_DIR).expanduser()


# -- transports -------------------------------------------------------------------------------


class _NotFound(Exception):
    """The remote has no such file (not retried)."""


class _Fatal(Exception):
    """A failure that retrying cannot fix (permissions)."""


class _TooSlow(OSError):
    """A download slower than ``MIN_DOWNLOAD_RATE`` after its first ``timeout`` seconds."""


class _Short(OSError):
    """The body ended before its announced length: the bytes received so far are kept and the
    next attempt asks for the rest (``Range``)."""


class _GaveUp(Exception):
    """The transport's own retries are spent (urllib3's ``Retry``): not retried again."""


class _Transport:
    """Opens one file of the store for reading from byte ``offset``: ``(stream, length of the
    body or None, offset served)``. A transport that cannot seek serves from 0."""

    def open(self, name: str, offset: int = 0) -> Tuple[IO[bytes], Optional[int], int]:
        raise NotImplementedError


#: Statuses urllib3 retries (with backoff, jitter and the server's ``Retry-After``).
_RETRY_STATUSES = frozenset({408, 425, 429, 500, 502, 503, 504})


class _HttpTransport(_Transport):
    """urllib3: pooled keep-alive connections shared by the threads of this process.

    Connection errors and the statuses above are retried inside urllib3 (``Retry``:
    exponential backoff from ``backoff`` capped at 10 s, with jitter, honouring
    ``Retry-After``). A body cut short after the headers is the cache's to retry: it resumes
    with a ``Range`` request from the bytes it already has."""

    def __init__(self, base: str, timeout: float, retries: int = 4, backoff: float = 0.25) -> None:
        import urllib3

        self.base = base.rstrip("/")
        self.timeout = timeout
        self._urllib3 = urllib3
        self.retry = urllib3.Retry(
            total=retries,
            connect=retries,
            read=retries,
            status=retries,
            other=0,
            allowed_methods=frozenset({"GET"}),
            status_forcelist=_RETRY_STATUSES,
            backoff_factor=backoff,
            backoff_max=10.0,
            backoff_jitter=backoff / 2,
            respect_retry_after_header=True,
            raise_on_status=True,
            redirect=5,
        )
        self._pid = os.getpid()
        self._pool = self._new_pool()

    def _new_pool(self) -> Any:
        return self._urllib3.PoolManager(
            num_pools=4,
            maxsize=16,
            headers={"User-Agent": "tempsample_rs"},
            timeout=self._urllib3.Timeout(connect=self.timeout, read=self.timeout),
            retries=self.retry,
        )

    def open(self, name: str, offset: int = 0) -> Tuple[IO[bytes], Optional[int], int]:
        if os.getpid() != self._pid:
            # A forked child must not share the parent's sockets.
            self._pid, self._pool = os.getpid(), self._new_pool()
        urllib3 = self._urllib3
        url = f"{self.base}/{urllib.parse.quote(name)}"
        headers = {"Range": f"bytes={offset}-"} if offset else {}
        try:
            resp = self._pool.request("GET", url, headers=headers, preload_content=False)
        except urllib3.exceptions.MaxRetryError as exc:
            reason = exc.reason
            what = (
                "cannot connect"
                if isinstance(reason, urllib3.exceptions.NewConnectionError)
                else "gave up"
            )
            raise _GaveUp(f"{what} after {self.retry.total + 1} request(s): {reason}") from None
        except urllib3.exceptions.HTTPError as exc:
            raise OSError(f"{type(exc).__name__}: {exc}") from None
        status = resp.status
        if status >= 400:
            resp.release_conn()
            if status in (404, 410):
                raise _NotFound(f"HTTP {status} {resp.reason}")
            if status in (401, 403):
                raise _Fatal(f"HTTP {status} {resp.reason}")
            raise OSError(f"HTTP {status} {resp.reason}")
        served = 0
        if status == 206:
            # "bytes START-END/TOTAL": resume only from where we asked.
            content_range = resp.headers.get("Content-Range", "")
            start = content_range.removeprefix("bytes ").split("-", 1)[0]
            if not start.isdigit() or int(start) != offset:
                resp.release_conn()
                raise OSError(f"asked for bytes from {offset}, got Content-Range {content_range!r}")
            served = offset
        length = resp.headers.get("Content-Length")
        return resp, (int(length) if length is not None and length.isdigit() else None), served


class _FileTransport(_Transport):
    def __init__(self, url: str) -> None:
        parsed = urllib.parse.urlparse(url)
        if parsed.netloc not in ("", "localhost"):
            raise InvalidArgumentError(f"{url}: file:// URLs must name a local path")
        self.root = Path(urllib.parse.unquote(parsed.path))

    def open(self, name: str, offset: int = 0) -> Tuple[IO[bytes], Optional[int], int]:
        path = self.root / name
        # The confinement of a local open: symlinks may not lead out of the store, and only
        # regular files are read (a FIFO would block the open).
        try:
            inside = path.resolve().is_relative_to(self.root.resolve())
        except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop
            raise _Fatal(f"cannot resolve {path}: {exc}") from None
        if not inside:
            raise _Fatal(f"{path} resolves to {path.resolve()}, outside the store directory")
        try:
            f = open_regular(path, RemoteStoreError)
        except FileNotFoundError:
            raise _NotFound("no such file") from None
        except PermissionError as exc:
            raise _Fatal(str(exc)) from None
        except RemoteStoreError as exc:
            raise _Fatal(str(exc)) from None
        size = os.fstat(f.fileno()).st_size
        offset = min(offset, size)
        f.seek(offset)
        return f, size - offset, offset


class _FsspecTransport(_Transport):
    def __init__(self, url: str) -> None:
        try:
            import fsspec
        except ImportError:
            raise RemoteStoreError(
                f"{url}: opening a {url.split('://', 1)[0]}:// store needs the fsspec package "
                "(pip install 'tempsample_rs[remote]', plus the protocol's own package, e.g. "
                "s3fs or gcsfs); http(s):// and file:// work without it"
            ) from None
        try:
            self.fs, root = fsspec.core.url_to_fs(url)
        except (ImportError, ValueError) as exc:
            raise RemoteStoreError(f"{url}: fsspec cannot open this URL: {exc}") from None
        self.root = root.rstrip("/")

    def open(self, name: str, offset: int = 0) -> Tuple[IO[bytes], Optional[int], int]:
        path = f"{self.root}/{name}"
        try:
            f = self.fs.open(path, "rb")
        except FileNotFoundError:
            raise _NotFound("no such file") from None
        except PermissionError as exc:
            raise _Fatal(str(exc)) from None
        size = getattr(f, "size", None)
        if not isinstance(size, int):
            return f, None, 0
        offset = min(offset, size)
        if offset:
            f.seek(offset)  # fsspec's buffered files read from here with ranged requests
        return f, size - offset, offset


class _OfflineTransport(_Transport):
    """Offline mode: every fetch fails at once, naming the file that is not cached."""

    def __init__(self, url: str) -> None:
        self.url = url

    def open(self, name: str, offset: int = 0) -> Tuple[IO[bytes], Optional[int], int]:
        raise _Fatal(
            "offline (offline=True or TEMPSAMPLE_OFFLINE=1) and this file is not in the cache; "
            "open the store once online to fetch it"
        )


def _transport(url: str, timeout: float, retries: int = 4, backoff: float = 0.25) -> _Transport:
    scheme = url.split("://", 1)[0].lower()
    if scheme in ("http", "https"):
        return _HttpTransport(url, timeout, retries, backoff)
    if scheme == "file":
        return _FileTransport(url)
    return _FsspecTransport(url)


# -- cache ------------------------------------------------------------------------------------


@dataclass
class CacheStats:
    """Counters of this process (children of a fork start from zero).

    ``hits`` / ``misses``: shards a gather needed that were / were not resident when it asked
    (a shard prefetched in time is a hit). ``downloads`` and ``bytes_downloaded`` count
    verified shard downloads (prefetched ones included, also in ``prefetched``);
    ``failed_attempts``: downloads retried (dropped connection, wrong size or checksum).
    ``resident_bytes`` / ``resident_shards``: what the shared cache holds now.
    """

    hits: int = 0
    misses: int = 0
    downloads: int = 0
    bytes_downloaded: int = 0
    prefetched: int = 0
    evictions: int = 0
    failed_attempts: int = 0
    #: Bytes read off the network (or the source), failed and resumed attempts included.
    bytes_received: int = 0
    resident_bytes: int = 0
    resident_shards: int = 0

    @property
    def hit_rate(self) -> float:
        total = self.hits + self.misses
        return self.hits / total if total else 0.0

    def as_dict(self) -> Dict[str, Any]:
        out = asdict(self)
        out["hit_rate"] = self.hit_rate
        return out


_LIVE: weakref.WeakSet[RemoteCache] = weakref.WeakSet()


def _after_fork_in_child() -> None:
    for cache in list(_LIVE):
        cache._after_fork()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


class RemoteCache:
    """The local cache of one remote store; one per open :class:`~tempsample_rs.Store`.

    Use :func:`open_cache`; the Store calls :meth:`acquire` around every gather.
    """

    def __init__(
        self,
        url: str,
        root: Path,
        manifest: Dict[str, Any],
        transport: _Transport,
        cache_bytes: Optional[int],
        retries: int,
        backoff: float,
        prefetch_threads: int,
    ) -> None:
        self.url = url
        self.root = root
        self.cache_bytes = cache_bytes
        self.retries = retries
        self.backoff = backoff
        self.prefetch_threads = prefetch_threads
        self._transport = transport
        self._meta = root / _CACHE_META
        self._files: List[str] = [s["file"] for s in manifest["shards"]]
        self._sizes: List[int] = [int(s["num_bytes"]) for s in manifest["shards"]]
        self._hashes: List[int] = [_hex64(s["xxh3_64"]) for s in manifest["shards"]]
        self._core: Any = None  # set by the Store once the core has opened `root`
        self._reset_process_state()
        _LIVE.add(self)

    def _reset_process_state(self) -> None:
        self._mu = threading.Lock()
        self._attached: Set[int] = set()
        self._pins: Dict[int, int] = {}
        self._touched: Set[int] = set()
        self._last_flush = time.monotonic()
        self._inflight: Set[int] = set()
        # Prefetched (or being prefetched) and not used by a gather yet: shard -> bytes.
        self._ahead: Dict[int, int] = {}
        self._executor: Optional[ThreadPoolExecutor] = None
        self._held_fds: Set[int] = set()
        self._fds_mu = threading.Lock()
        self._stats = CacheStats()
        # The last error a background download hit (for debugging; not raised).
        self._prefetch_error: Optional[BaseException] = None

    def _after_fork(self) -> None:
        # Lock files another thread held at the fork: drop the child's copies, or the child
        # would keep the parent's flock alive until it exits.
        for fd in list(self._held_fds):
            with contextlib.suppress(OSError):
                os.close(fd)
        attached = set(self._attached)  # the inherited maps stay valid in the child
        self._reset_process_state()
        self._attached = attached

    def bind(self, core: Any) -> None:
        self._core = core

    # -- paths and locks --------------------------------------------------------------------

    def shard_path(self, shard: int) -> Path:
        return self.root / self._files[shard]

    @contextlib.contextmanager
    def _flock(self, name: str) -> Iterator[None]:
        fd = os.open(self._meta / name, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        with self._fds_mu:
            self._held_fds.add(fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            with self._fds_mu:
                self._held_fds.discard(fd)
            os.close(fd)  # closing releases the flock

    def _shard_lock(self, shard: int) -> contextlib.AbstractContextManager[None]:
        return self._flock(f"shard-{shard:06d}.lock")

    def _lru_lock(self) -> contextlib.AbstractContextManager[None]:
        return self._flock("lru.lock")

    # -- what the Store calls ---------------------------------------------------------------

    @contextlib.contextmanager
    def acquire(self, shards: Iterable[int]) -> Iterator[None]:
        """Makes ``shards`` resident and mapped, and keeps this process from evicting them
        until the block ends."""
        wanted = sorted({int(s) for s in shards})
        need = sum(self._sizes[s] for s in wanted)
        if self.cache_bytes is not None and need > self.cache_bytes:
            raise RemoteStoreError(
                f"{self.url}: one gather needs {len(wanted)} shards of {need} bytes in total, "
                f"more than cache_bytes = {self.cache_bytes}; raise cache_bytes or gather "
                "fewer ids at once"
            )
        with self._mu:
            for s in wanted:
                self._pins[s] = self._pins.get(s, 0) + 1
            unmapped = [s for s in wanted if s not in self._attached]
            for s in wanted:
                self._ahead.pop(s, None)
            self._touched.update(s for s in wanted if s in self._attached)
        try:
            self._maybe_flush()  # before any eviction, so the LRU order is current
            # Resident but not mapped by this process yet (another process or the prefetcher
            # fetched it): a hit as well.
            missing = [s for s in unmapped if not self.shard_path(s).exists()]
            with self._mu:
                self._stats.hits += len(wanted) - len(missing)
                self._stats.misses += len(missing)
            if len(missing) > 1 and self.prefetch_threads > 0:
                self.prefetch(missing, limit=False)  # fetch them in parallel
            for s in unmapped:
                self._make_present(s, attach=True)
            yield
        finally:
            with self._mu:
                for s in wanted:
                    left = self._pins[s] - 1
                    if left:
                        self._pins[s] = left
                    else:
                        del self._pins[s]

    def prefetch(self, shards: Iterable[int], limit: bool = True) -> int:
        """Downloads ``shards`` in the background (those not resident yet, in order); returns
        how many were submitted. With ``limit``, shards prefetched and not used by a gather
        yet hold at most a quarter of ``cache_bytes``, so that prefetching neither evicts
        what is in use nor evicts its own shards before they are read. Errors are not raised
        here: the gather that needs the shard retries and raises."""
        if self.prefetch_threads <= 0:
            return 0
        cap = None if (self.cache_bytes is None or not limit) else max(self.cache_bytes // 4, 1)
        submitted = 0
        for s in shards:
            s = int(s)
            with self._mu:
                if s in self._inflight or s in self._attached or s in self._ahead:
                    continue
                size = self._sizes[s]
                ahead = sum(self._ahead.values())
                if cap is not None and ahead and ahead + size > cap:
                    break
                self._inflight.add(s)
                if limit:
                    self._ahead[s] = size
                if self._executor is None:
                    self._executor = ThreadPoolExecutor(
                        self.prefetch_threads, thread_name_prefix="tempsample-prefetch"
                    )
                executor = self._executor
            executor.submit(self._prefetch_one, s)
            submitted += 1
        return submitted

    def _prefetch_one(self, shard: int) -> None:
        downloaded = False
        try:
            path = self.shard_path(shard)
            if path.exists():
                with contextlib.suppress(OSError):
                    os.utime(path)  # used soon: keep it away from the LRU end
            else:
                downloaded = self._make_present(shard, attach=False, prefetch=True)
        except BaseException as exc:  # noqa: B036 - reported by the gather that needs it
            self._prefetch_error = exc
        finally:
            with self._mu:
                self._inflight.discard(shard)
                if not downloaded:
                    self._ahead.pop(shard, None)

    def stats(self) -> CacheStats:
        """This process's counters plus what the shared cache holds now."""
        with self._mu:
            out = CacheStats(**asdict(self._stats))
        present = self._resident()
        out.resident_shards = len(present)
        out.resident_bytes = sum(self._sizes[s] for s, _ in present)
        return out

    def verify(self) -> List[str]:
        """Downloads (through the cache) and checks every shard; returns the problems."""
        problems = []
        for s in range(len(self._files)):
            try:
                with self.acquire([s]):
                    pass
            except RemoteStoreError as exc:
                problems.append(str(exc))
        return problems

    def close(self) -> None:
        with self._mu:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)

    # -- residency --------------------------------------------------------------------------

    def _resident(self) -> List[Tuple[int, float]]:
        """``(shard, mtime)`` of every shard file in the cache."""
        out = []
        for s in range(len(self._files)):
            try:
                st = os.stat(self.shard_path(s))
            except FileNotFoundError:
                continue
            out.append((s, st.st_mtime))
        return out

    def _make_present(self, shard: int, attach: bool, prefetch: bool = False) -> bool:
        """Downloads ``shard`` unless it is in the cache (waiting for another process's
        download of it); maps it with ``attach``. Returns whether this call downloaded it."""
        path = self.shard_path(shard)
        with self._shard_lock(shard):
            with self._lru_lock():
                if path.exists():
                    os.utime(path)
                    if attach:
                        self._attach(shard)
                    return False
            self._remove_stale_parts(shard)
            tmp = self._download(shard)
            try:
                with self._lru_lock():
                    self._evict_for(shard)
                    os.replace(tmp, path)
                    if attach:
                        self._attach(shard)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
            with self._mu:
                self._stats.downloads += 1
                self._stats.bytes_downloaded += self._sizes[shard]
                if prefetch:
                    self._stats.prefetched += 1
        return True

    def _attach(self, shard: int) -> None:
        self._core.attach_shard(shard)
        with self._mu:
            self._attached.add(shard)

    def _evict_for(self, shard: int) -> None:
        """Under the LRU lock: deletes least-recently-used shards until ``shard`` fits."""
        if self.cache_bytes is None:
            return
        present = sorted(self._resident(), key=lambda p: (p[1], p[0]))
        used = sum(self._sizes[s] for s, _ in present)
        for s, _ in present:
            if used + self._sizes[shard] <= self.cache_bytes:
                break
            if s == shard:
                continue
            with self._mu:
                if self._pins.get(s):
                    continue  # the current gather needs it
                self._attached.discard(s)
                self._ahead.pop(s, None)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.shard_path(s))
            self._core.release_shard(s)
            used -= self._sizes[s]
            with self._mu:
                self._stats.evictions += 1
        # Still over only when concurrent gathers of this process pin the rest.

    def _maybe_flush(self) -> None:
        """At most once a second: refresh the mtime of the shards used since the last flush
        (the shared LRU order) and unmap shards another process evicted."""
        now = time.monotonic()
        if now - self._last_flush < 1.0:
            return
        with self._mu:
            self._last_flush = now
            touched, self._touched = self._touched, set()
            attached = set(self._attached)
        for s in attached:
            path = self.shard_path(s)
            try:
                if s in touched:
                    os.utime(path)
                elif not path.exists():
                    raise FileNotFoundError(path)
            except FileNotFoundError:
                with self._lru_lock():
                    with self._mu:
                        if self._pins.get(s) or path.exists():
                            continue
                        self._attached.discard(s)
                    self._core.release_shard(s)

    def _remove_stale_parts(self, shard: int) -> None:
        # Under the shard lock nobody else downloads this shard: leftovers are a dead
        # process's.
        path = self.shard_path(shard)
        prefix = f".{path.name}."
        with contextlib.suppress(FileNotFoundError):
            for entry in os.scandir(path.parent):
                if entry.name.startswith(prefix) and entry.name.endswith(".part"):
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(entry.path)

    # -- downloads --------------------------------------------------------------------------

    def _download(self, shard: int) -> Path:
        """Downloads a shard to a temp file beside its final name and checks it; returns the
        temp path. Raises RemoteStoreError after the retries."""
        name, size = self._files[shard], self._sizes[shard]
        path = self.shard_path(shard)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{threading.get_ident()}.part")
        self._fetch_with_retries(name, tmp, size, _xxh3_check(self._hashes[shard]))
        return tmp

    def _fetch_with_retries(
        self,
        name: str,
        dest: Path,
        size: Optional[int],
        check: Optional[Callable[[Path], Optional[str]]] = None,
        optional: bool = False,
    ) -> None:
        """Fetches ``name`` to ``dest`` with retries and exponential backoff; the size (if
        given) and ``check`` must pass. A missing optional file leaves no ``dest``."""
        attempts = self.retries + 1
        failures: List[str] = []
        for attempt in range(attempts):
            if attempt:
                # Exponential backoff with jitter, so processes that failed together do not
                # come back together.
                delay = min(self.backoff * (2 ** (attempt - 1)), 10.0)
                time.sleep(delay * (0.75 + random.random() / 2))
                with self._mu:
                    self._stats.failed_attempts += 1
            problem: Optional[str]
            keep = False  # a body cut short: resume from what arrived
            try:
                have = dest.stat().st_size if attempt and dest.exists() else 0
                received = self._fetch_once(name, dest, size, have)
                if size is not None and received != size:
                    problem = f"size mismatch: expected {size} bytes, received {received}"
                else:
                    problem = check(dest) if check is not None else None
            except _NotFound as exc:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(dest)
                if optional:
                    return
                raise RemoteStoreError(f"{self.url}: {name}: not found ({exc})") from None
            except (_Fatal, _GaveUp) as exc:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(dest)
                raise RemoteStoreError(f"{self.url}: {name}: {exc}") from None
            except _Short as exc:
                problem, keep = str(exc), True
            except (TimeoutError, OSError, http.client.HTTPException) as exc:
                problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            if problem is None:
                return
            failures.append(problem)
            if not keep:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(dest)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(dest)
        raise RemoteStoreError(
            f"{self.url}: {name}: download failed after {attempts} attempt(s) "
            f"({self.retries} retries); last error: {failures[-1]}"
            + ("" if len(set(failures)) == 1 else f"; all errors: {'; '.join(failures)}")
        )

    def _fetch_once(self, name: str, dest: Path, size: Optional[int], have: int = 0) -> int:
        """One request for ``name`` into ``dest``, asking for the bytes from ``have`` on (a
        partial download kept from the previous attempt); returns the bytes ``dest`` holds.
        A server that ignores the range sends everything and ``dest`` starts over."""
        # Files without a manifest size (the manifest, sidecars) are capped while they stream.
        cap = _MAX_SMALL_FILE if size is None else size
        timeout = getattr(self._transport, "timeout", None)
        t0 = time.monotonic()
        stream, length, served = self._transport.open(name, have)
        try:
            total = None if length is None else served + length
            if total is not None and size is not None and total != size:
                raise OSError(f"the server announces {total} bytes, the manifest {size}")
            if total is not None and total > cap:
                raise _Fatal(f"the server announces {total} bytes, more than the {cap} accepted")
            received = served
            with open(dest, "r+b" if served and dest.exists() else "wb") as f:
                f.seek(served)
                f.truncate()
                # read1 hands over what has arrived, so a body cut short keeps its bytes
                # (urllib3's read(n) discards a partial buffer when the connection drops) and
                # the download deadline is checked as bytes trickle in.
                read = getattr(stream, "read1", None) or stream.read
                try:
                    while True:
                        chunk = read(_CHUNK)
                        if not chunk:
                            break
                        f.write(chunk)
                        received += len(chunk)
                        with self._mu:
                            self._stats.bytes_received += len(chunk)
                        if received > cap:
                            if size is None:
                                raise _Fatal(f"larger than {cap} bytes (stopped reading there)")
                            break
                        elapsed = time.monotonic() - t0
                        if timeout is not None and elapsed > timeout + received / MIN_DOWNLOAD_RATE:
                            raise _TooSlow(
                                f"too slow: {received} bytes in {elapsed:.1f} s (after its first "
                                f"{timeout:g} s a download must average {MIN_DOWNLOAD_RATE} B/s)"
                            )
                except _TooSlow:
                    raise
                except (OSError, http.client.HTTPException, urllib3.exceptions.HTTPError) as exc:
                    f.flush()
                    raise _Short(
                        f"connection closed after {received} of {total} bytes "
                        f"({type(exc).__name__})"
                    ) from None
                f.flush()
                os.fsync(f.fileno())
            if total is not None and received < total:
                raise _Short(f"connection closed after {received} of {total} bytes")
            return received
        finally:
            stream.close()


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{threading.get_ident()}.part")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _xxh3_check(want: int) -> Callable[[Path], Optional[str]]:
    def check(received: Path) -> Optional[str]:
        got, _ = _core.xxh3_file(os.fspath(received))
        if got != want:
            return f"xxh3-64 checksum mismatch: expected {want:016x}, got {got:016x}"
        return None

    return check


def _fetch_file(
    cache: RemoteCache, name: str, dest: Path, entry: Optional[Dict[str, Any]], optional: bool
) -> bool:
    """Fetches one small file to ``dest`` (checked against its manifest ``entry`` if given)
    through a temp file; returns False if it is optional and the remote has none."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}-{threading.get_ident()}.part")
    size = None if entry is None else int(entry["num_bytes"])
    check = None if entry is None else _xxh3_check(_hex64(entry["xxh3_64"]))
    try:
        cache._fetch_with_retries(name, tmp, size, check, optional=optional)
        if not tmp.exists():
            return False
        if tmp.stat().st_size > _MAX_SMALL_FILE:
            raise RemoteStoreError(f"{cache.url}: {name}: larger than {_MAX_SMALL_FILE} bytes")
        os.replace(tmp, dest)
        return True
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def open_cache(
    url: str,
    cache_dir: Optional[Any],
    cache_bytes: Optional[int],
    retries: int = 4,
    timeout: float = 30.0,
    backoff: float = 0.25,
    prefetch_threads: int = 4,
    offline: Optional[bool] = None,
) -> RemoteCache:
    """Fetches the manifest and the small files of the store at ``url`` into its cache
    directory and returns the cache (the caller opens the core on ``cache.root``).

    ``offline`` (default: ``$TEMPSAMPLE_OFFLINE`` is ``1``/``true``/``yes``): no network at all;
    the copy of the store this cache last opened for ``url`` is used, and a shard that is not
    cached raises :class:`RemoteStoreError`. Online, if the manifest cannot be fetched (no
    connection, server errors; not a 404) and the cache holds a copy, that copy is opened with
    a warning, and shard downloads are still attempted."""
    if cache_bytes is not None and (
        isinstance(cache_bytes, bool) or not isinstance(cache_bytes, int) or cache_bytes <= 0
    ):
        raise InvalidArgumentError(f"cache_bytes must be an int > 0 or None, got {cache_bytes!r}")
    for name, value in (("retries", retries), ("prefetch_threads", prefetch_threads)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise InvalidArgumentError(f"{name} must be an int >= 0, got {value!r}")
    url = url.rstrip("/")
    if offline is None:
        offline = os.environ.get("TEMPSAMPLE_OFFLINE", "").strip().lower() in ("1", "true", "yes")
    base = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    base.mkdir(parents=True, exist_ok=True)
    pointer = base / _LATEST_DIR / f"{hashlib.sha256(url.encode()).hexdigest()[:20]}.json"
    options = (cache_bytes, retries, backoff, prefetch_threads)
    if offline:
        return _open_cached(url, base, pointer, _OfflineTransport(url), options)
    transport = _transport(url, float(timeout), int(retries), float(backoff))

    # The manifest decides the store id, so it is fetched before anything else.
    probe = RemoteCache(
        url, base, {"shards": []}, transport, cache_bytes, retries, backoff, prefetch_threads
    )
    scratch = base / f".manifest.{os.getpid()}-{threading.get_ident()}.json"
    try:
        _fetch_file(probe, "manifest.json", scratch, None, optional=False)
        manifest_bytes = scratch.read_bytes()
    except RemoteStoreError as exc:
        if ": not found (" in str(exc) or not pointer.exists():
            raise
        warnings.warn(
            f"{url}: the manifest could not be fetched ({exc}); using the copy of the store "
            f"in the cache (shards not cached there are still downloaded when reachable)",
            stacklevel=3,
        )
        return _open_cached(url, base, pointer, transport, options)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(scratch)
    try:
        manifest = json.loads(manifest_bytes)
        small = [(manifest["episodes"]["file"], manifest["episodes"])]
        if manifest.get("stats"):
            small.append((manifest["stats"]["file"], manifest["stats"]))
        for s in manifest["shards"]:
            int(s["num_bytes"]), _hex64(s["xxh3_64"]), str(s["file"])
        for _name, entry in small:
            _hex64(entry["xxh3_64"])
    except RecursionError:
        raise RemoteStoreError(f"{url}: manifest.json is nested too deeply to parse") from None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise RemoteStoreError(
            f"{url}: manifest.json is not a tempsample store manifest ({exc})"
        ) from None
    store_id = hashlib.sha256(url.encode() + b"\0" + manifest_bytes).hexdigest()[:20]
    for name in [n for n, _ in small] + [s["file"] for s in manifest["shards"]]:
        _check_name(url, name)
    root = base / store_id
    (root / _CACHE_META).mkdir(parents=True, exist_ok=True)
    cache = RemoteCache(
        url, root, manifest, transport, cache_bytes, retries, backoff, prefetch_threads
    )
    with cache._flock("open.lock"):
        if not (root / "manifest.json").exists():
            for name, entry in small:
                _fetch_file(cache, name, root / name, entry, optional=False)
            for name in SIDECAR_FILES:
                _fetch_file(cache, name, root / name, None, optional=True)
            (root / "shards").mkdir(exist_ok=True)
            info = {"url": url, "manifest_sha256": hashlib.sha256(manifest_bytes).hexdigest()}
            _write_atomic(root / _CACHE_META / "source.json", json.dumps(info).encode())
            _write_atomic(root / "manifest.json", manifest_bytes)  # last: marks it complete
    pointer.parent.mkdir(exist_ok=True)
    _write_atomic(pointer, json.dumps({"url": url, "store_id": store_id}).encode())
    return cache


def _open_cached(
    url: str, base: Path, pointer: Path, transport: _Transport, options: Tuple[Any, ...]
) -> RemoteCache:
    """The cache of the store this cache directory last opened for ``url``, without the
    network (its manifest and small files are complete: the manifest is written last)."""
    try:
        info = json.loads(pointer.read_text())
        root = base / str(info["store_id"])
        manifest = json.loads((root / "manifest.json").read_bytes())
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        raise RemoteStoreError(
            f"{url}: no usable cached copy under {base} to open without the network ({exc}); "
            "open the store once online first"
        ) from None
    cache_bytes, retries, backoff, prefetch_threads = options
    return RemoteCache(
        url, root, manifest, transport, cache_bytes, retries, backoff, prefetch_threads
    )


def _check_name(url: str, name: str) -> None:
    parts = name.split("/")
    if name.startswith("/") or "\\" in name or any(p in ("", ".", "..") for p in parts):
        raise RemoteStoreError(f"{url}: manifest.json names {name!r}, a path leaving the store")
