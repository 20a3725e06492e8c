"""Photo storage behind one interface (DESIGN §12, STYLE 9).

Objects are opaque bytes under slash-separated keys; photos are stored content-addressed
(`content_key`). `storage_from_url(STORAGE_URL)` picks the backend:

- ``file:///abs/path``  -> `LocalStorage` (embedded default, ``file://<instance>/photos``)
- ``s3://bucket/prefix?endpoint_url=…&region=…`` -> `S3Storage` (boto3; scale-out)
- ``memory://``  -> `MemoryStorage` (the fake, for tests)

Every backend makes writes atomic: a reader sees either the old object, the new one or none,
never a partial one. Keys are validated identically everywhere, so a key that works against
the fake works against S3 and on disk.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import secrets
import shutil
import stat
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable
from urllib.parse import parse_qsl, unquote, urlsplit

if TYPE_CHECKING:  # boto3 is imported lazily: the embedded default must not need it.
    from botocore.config import Config

log = logging.getLogger(__name__)

__all__ = [
    "LocalStorage",
    "MemoryStorage",
    "S3Storage",
    "Storage",
    "StorageError",
    "StorageKeyNotFound",
    "StorageRangeNotSatisfiable",
    "content_key",
    "storage_from_url",
]

#: Marker in the names of in-flight temporary files; keys may not contain it.
TEMP_MARKER = ".tmp-"
_TEMP_NAME = re.compile(re.escape(TEMP_MARKER) + r"[0-9a-f]{16}\Z")
_MAX_KEY_LEN = 1024  # S3's limit, in UTF-8 bytes; applied everywhere so backends agree
_COPY_CHUNK = 1 << 20
_SHA256_HEX = re.compile(r"[0-9a-f]{64}\Z")
_EXT = re.compile(r"[a-z0-9]{1,16}\Z")


class StorageError(Exception):
    """A storage operation failed or was refused (bad key, I/O error, backend error)."""


class StorageKeyNotFound(StorageError, KeyError):
    """No object is stored under the key."""

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key

    def __str__(self) -> str:  # KeyError's str() would quote the repr
        return f"no stored object under key {self.key!r}"


class StorageRangeNotSatisfiable(StorageError):
    """`get_range` asked for a start at or beyond the object's end (HTTP 416)."""

    def __init__(self, key: str, start: int, size: int) -> None:
        super().__init__(f"range start {start} is beyond the {size}-byte object {key!r}")
        self.key, self.start, self.size = key, start, size


@runtime_checkable
class Storage(Protocol):
    """Byte objects under slash-separated keys. All methods raise `StorageError`."""

    @property
    def url(self) -> str:
        """The STORAGE_URL this storage was made from."""
        ...

    def put(self, key: str, data: bytes) -> None:
        """Store `data` under `key`, replacing any object; atomic for readers."""
        ...

    def put_file(self, key: str, path: Path) -> None:
        """Like `put`, streaming from a file on disk (for big files)."""
        ...

    def get(self, key: str) -> bytes:
        """The whole object; `StorageKeyNotFound` when absent."""
        ...

    def get_range(self, key: str, start: int, end: int) -> bytes:
        """Bytes `start..end` inclusive (HTTP Range semantics: `end` is clamped to the last
        byte; a `start` at or past the end raises `StorageRangeNotSatisfiable`)."""
        ...

    def size(self, key: str) -> int:
        """Object size in bytes."""
        ...

    def exists(self, key: str) -> bool: ...

    def delete(self, key: str) -> None:
        """Remove the object; deleting an absent key is not an error."""
        ...

    def keys(self, prefix: str = "") -> Iterator[str]:
        """Every stored key starting with `prefix` (a string prefix, as in S3), in
        lexicographic order."""
        ...

    def local_path(self, key: str) -> Path | None:
        """A real file for the key when the backend is on local disk (lets the web layer use
        sendfile), else None."""
        ...

    def modified_at(self, key: str) -> datetime:
        """When the object was last written, timezone-aware UTC."""
        ...


# --------------------------------------------------------------------------- keys


def _check_key(key: object) -> str:
    """Refuse keys that could escape a root or mean different things on different backends."""
    if not isinstance(key, str):
        raise StorageError(f"storage key must be a string, got {type(key).__name__}")
    if not key:
        raise StorageError("storage key is empty")
    _check_path_text(key, what="key")
    if key.endswith("/"):
        raise StorageError(f"storage key {key!r} ends with '/'")
    return key


def _check_prefix(prefix: object) -> str:
    if not isinstance(prefix, str):
        raise StorageError(f"storage prefix must be a string, got {type(prefix).__name__}")
    if prefix:
        _check_path_text(prefix.removesuffix("/"), what="prefix")
    return prefix


def _check_path_text(text: str, *, what: str) -> None:
    if len(text.encode("utf-8", "surrogatepass")) > _MAX_KEY_LEN:
        raise StorageError(f"storage {what} is longer than {_MAX_KEY_LEN} bytes")
    if text.startswith("/"):
        raise StorageError(f"storage {what} {text!r} is absolute")
    if "\\" in text:
        raise StorageError(f"storage {what} {text!r} contains a backslash")
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in text):
        raise StorageError(f"storage {what} {text!r} contains a control character (or NUL)")
    if TEMP_MARKER in text:
        raise StorageError(f"storage {what} {text!r} contains the temp-file marker")
    for part in text.split("/"):
        if part in ("", ".", ".."):
            raise StorageError(f"storage {what} {text!r} has an empty, '.' or '..' segment")


def content_key(sha256_hex: str, ext: str, prefix: str = "photos") -> str:
    """`prefix/ab/cd/abcd….ext` for a SHA-256 digest: two levels of fan-out keep any one
    directory (or S3 listing page) small. `ext` may carry a leading dot; "" means none."""
    if not isinstance(sha256_hex, str) or not _SHA256_HEX.match(sha256_hex.lower()):
        raise StorageError(f"not a SHA-256 hex digest: {sha256_hex!r}")
    digest = sha256_hex.lower()
    ext = ext.lower().removeprefix(".")
    if ext and not _EXT.match(ext):
        raise StorageError(f"file extension {ext!r} must be 1-16 letters or digits")
    name = f"{digest}.{ext}" if ext else digest
    key = f"{digest[:2]}/{digest[2:4]}/{name}"
    if prefix:
        key = f"{_check_prefix(prefix).strip('/')}/{key}"
    return _check_key(key)


def _check_range(start: int, end: int) -> None:
    if not (isinstance(start, int) and isinstance(end, int)):
        raise StorageError("range bounds must be integers")
    if start < 0 or end < start:
        raise StorageError(f"invalid byte range {start}-{end}")


def _check_data(data: object) -> bytes:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise StorageError(f"data must be bytes, got {type(data).__name__}")
    return bytes(data)


def _check_source(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise StorageError(f"put_file source is not a regular file: {path}")
    return path


# --------------------------------------------------------------------------- local disk


def _fsync_dir(directory: Path) -> None:
    """Make a rename or a new entry in `directory` durable (POSIX needs the dir fsynced)."""
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError as exc:  # some filesystems (and non-POSIX platforms) refuse dir fsync
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


class LocalStorage:
    """Objects as files under `root`; key `a/b/c.jpg` is the file `root/a/b/c.jpg`.

    Writes go to `<name>.tmp-<16 hex>` in the target directory, are fsynced, renamed onto the
    final name with `os.replace` and the directory is fsynced, so a crash leaves either the
    old object or the new one plus, at worst, a stray temp file (`stale_temp_files`).
    Empty fan-out directories are never removed: a concurrent writer may be about to use one.
    """

    def __init__(self, root: Path | str, *, url: str | None = None) -> None:
        root = Path(root)
        if not root.is_absolute():
            raise StorageError(f"local storage root must be an absolute path: {root}")
        self._root = root
        self._url = url or root.as_uri()
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot create storage root {root}: {exc}") from exc

    def __repr__(self) -> str:
        return f"LocalStorage({str(self._root)!r})"

    @property
    def url(self) -> str:
        return self._url

    @property
    def root(self) -> Path:
        return self._root

    def _path(self, key: str) -> Path:
        return self._root.joinpath(*_check_key(key).split("/"))

    def _make_parents(self, path: Path) -> None:
        missing: list[Path] = []
        parent = path.parent
        while parent != self._root and not parent.is_dir():
            missing.append(parent)
            parent = parent.parent
        for directory in reversed(missing):
            try:
                directory.mkdir()
            except FileExistsError:
                if not directory.is_dir():
                    raise
                continue  # a concurrent writer made it; it fsyncs its parent
            _fsync_dir(directory.parent)

    def _write_atomic(self, key: str, write: Any) -> None:
        """Run `write(fileobj)` into a fresh temp file, then publish it under `key`."""
        path = self._path(key)
        tmp = path.with_name(path.name + TEMP_MARKER + secrets.token_hex(8))
        try:
            self._make_parents(path)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            try:
                fileobj = os.fdopen(fd, "wb")
            except BaseException:
                os.close(fd)
                raise
            with fileobj:
                write(fileobj)
                fileobj.flush()
                os.fsync(fileobj.fileno())
            os.replace(tmp, path)
            _fsync_dir(path.parent)
        except Exception as exc:
            # An ordinary failure cleans up; a real crash cannot, which is what
            # stale_temp_files is for.
            tmp.unlink(missing_ok=True)
            if isinstance(exc, StorageError):
                raise
            raise StorageError(f"cannot store {key!r}: {exc}") from exc

    def put(self, key: str, data: bytes) -> None:
        payload = _check_data(data)
        self._write_atomic(key, lambda f: f.write(payload))

    def put_file(self, key: str, path: Path) -> None:
        source = _check_source(path)

        def copy(dst: Any) -> None:
            with source.open("rb") as src:
                shutil.copyfileobj(src, dst, _COPY_CHUNK)

        self._write_atomic(key, copy)

    def _stat(self, key: str) -> os.stat_result:
        path = self._path(key)
        try:
            st = path.stat()
        except (FileNotFoundError, NotADirectoryError):
            raise StorageKeyNotFound(key) from None
        except OSError as exc:
            raise StorageError(f"cannot stat {key!r}: {exc}") from exc
        if not stat.S_ISREG(st.st_mode):
            raise StorageKeyNotFound(key)
        return st

    def get(self, key: str) -> bytes:
        path = self._path(key)
        try:
            return path.read_bytes()
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            raise StorageKeyNotFound(key) from None
        except OSError as exc:
            raise StorageError(f"cannot read {key!r}: {exc}") from exc

    def get_range(self, key: str, start: int, end: int) -> bytes:
        _check_range(start, end)
        path = self._path(key)
        try:
            with path.open("rb") as f:
                size = os.fstat(f.fileno()).st_size
                if start >= size:
                    raise StorageRangeNotSatisfiable(key, start, size)
                f.seek(start)
                return f.read(min(end, size - 1) - start + 1)
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            raise StorageKeyNotFound(key) from None
        except OSError as exc:
            raise StorageError(f"cannot read {key!r}: {exc}") from exc

    def size(self, key: str) -> int:
        return self._stat(key).st_size

    def exists(self, key: str) -> bool:
        try:
            self._stat(key)
        except StorageKeyNotFound:
            return False
        return True

    def delete(self, key: str) -> None:
        path = self._path(key)
        try:
            path.unlink()
        except (FileNotFoundError, NotADirectoryError):
            return
        except IsADirectoryError:
            return  # a "directory" is a prefix, not an object: nothing stored under the key
        except OSError as exc:
            raise StorageError(f"cannot delete {key!r}: {exc}") from exc

    def keys(self, prefix: str = "") -> Iterator[str]:
        prefix = _check_prefix(prefix)
        # Start at the deepest directory the prefix names fully; filter the rest by string.
        head, _, _ = prefix.rpartition("/")
        start_dir = self._root.joinpath(*head.split("/")) if head else self._root
        base = f"{head}/" if head else ""
        for key in self._walk(start_dir, base):
            if key.startswith(prefix):
                yield key

    def _walk(self, directory: Path, base: str) -> Iterator[str]:
        try:
            entries = list(os.scandir(directory))
        except (FileNotFoundError, NotADirectoryError):
            return
        except OSError as exc:
            raise StorageError(f"cannot list {directory}: {exc}") from exc
        # Sorting a directory's entries as "name/" (dirs) and "name" (files) yields keys in
        # the same global lexicographic order S3 lists them in.
        tagged = sorted(
            (e.name + "/" if e.is_dir(follow_symlinks=False) else e.name, e) for e in entries
        )
        for name, entry in tagged:
            if name.endswith("/"):
                yield from self._walk(Path(entry.path), base + name)
            elif entry.is_file(follow_symlinks=False) and not _TEMP_NAME.search(name):
                yield base + name

    def local_path(self, key: str) -> Path:
        """The file holding `key` (always inside `root`); `StorageKeyNotFound` when absent."""
        self._stat(key)
        return self._path(key)

    def modified_at(self, key: str) -> datetime:
        return datetime.fromtimestamp(self._stat(key).st_mtime, tz=UTC)

    def stale_temp_files(self, older_than_s: float) -> list[Path]:
        """Temp files left by writers that died, untouched for more than `older_than_s`
        seconds (pick it well above the longest upload, so live writers are spared)."""
        if not isinstance(older_than_s, int | float) or older_than_s < 0:
            raise StorageError(f"older_than_s must be a non-negative number: {older_than_s!r}")
        cutoff = time.time() - older_than_s
        stale: list[Path] = []
        for dirpath, _dirnames, filenames in os.walk(self._root):
            for name in filenames:
                if not _TEMP_NAME.search(name):
                    continue
                path = Path(dirpath, name)
                try:
                    if path.stat().st_mtime <= cutoff:
                        stale.append(path)
                except FileNotFoundError:
                    continue  # its writer finished (or cleaned up) meanwhile
        return sorted(stale)

    def remove_stale_temp_files(self, older_than_s: float) -> list[Path]:
        """Delete what `stale_temp_files(older_than_s)` finds; returns the paths removed."""
        removed: list[Path] = []
        for path in self.stale_temp_files(older_than_s):
            try:
                path.unlink()
            except FileNotFoundError:
                continue
            except OSError as exc:
                raise StorageError(f"cannot remove stale temp file {path}: {exc}") from exc
            removed.append(path)
        if removed:
            log.info("removed %d stale storage temp files under %s", len(removed), self._root)
        return removed


# --------------------------------------------------------------------------- memory (the fake)


class MemoryStorage:
    """Objects in a dict, for tests; same key rules and errors as the real backends."""

    def __init__(self, *, url: str = "memory://") -> None:
        self._url = url
        self._objects: dict[str, tuple[bytes, datetime]] = {}
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"MemoryStorage({len(self._objects)} objects)"

    @property
    def url(self) -> str:
        return self._url

    def put(self, key: str, data: bytes) -> None:
        key, payload = _check_key(key), _check_data(data)
        with self._lock:
            self._objects[key] = (payload, datetime.now(UTC))

    def put_file(self, key: str, path: Path) -> None:
        key = _check_key(key)
        try:
            payload = _check_source(path).read_bytes()
        except OSError as exc:
            raise StorageError(f"cannot read {path}: {exc}") from exc
        self.put(key, payload)

    def _entry(self, key: str) -> tuple[bytes, datetime]:
        key = _check_key(key)
        with self._lock:
            entry = self._objects.get(key)
        if entry is None:
            raise StorageKeyNotFound(key)
        return entry

    def get(self, key: str) -> bytes:
        return self._entry(key)[0]

    def get_range(self, key: str, start: int, end: int) -> bytes:
        _check_range(start, end)
        data = self._entry(key)[0]
        if start >= len(data):
            raise StorageRangeNotSatisfiable(key, start, len(data))
        return data[start : end + 1]

    def size(self, key: str) -> int:
        return len(self._entry(key)[0])

    def exists(self, key: str) -> bool:
        key = _check_key(key)
        with self._lock:
            return key in self._objects

    def delete(self, key: str) -> None:
        key = _check_key(key)
        with self._lock:
            self._objects.pop(key, None)

    def keys(self, prefix: str = "") -> Iterator[str]:
        prefix = _check_prefix(prefix)
        with self._lock:
            matching = sorted(k for k in self._objects if k.startswith(prefix))
        yield from matching

    def local_path(self, key: str) -> None:
        _check_key(key)
        return None

    def modified_at(self, key: str) -> datetime:
        return self._entry(key)[1]


# --------------------------------------------------------------------------- S3


class _S3InvalidRange(StorageError):
    """Internal: S3 answered 416; `get_range` turns it into StorageRangeNotSatisfiable."""


class S3Storage:
    """Objects in an S3 (or S3-compatible: MinIO, Ceph, moto) bucket under `prefix`.

    `put_object` and multipart uploads publish atomically on S3, so no temp keys are needed.
    Credentials come from the arguments or boto3's usual chain (AWS_ACCESS_KEY_ID, …).
    The client is created on first use, once, under a lock: boto3 clients are thread-safe,
    sessions are not, so each storage owns one session and one client.
    """

    #: Keys per list_objects_v2 request (S3's maximum is 1000).
    list_page_size = 1000

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        *,
        url: str | None = None,
        endpoint_url: str | None = None,
        region_name: str | None = None,
        aws_access_key_id: str | None = None,
        aws_secret_access_key: str | None = None,
        aws_session_token: str | None = None,
        addressing_style: str | None = None,
        config: Config | None = None,
    ) -> None:
        if not bucket or not re.fullmatch(r"[a-z0-9][a-z0-9.\-]{1,61}[a-z0-9]", bucket):
            raise StorageError(f"invalid S3 bucket name: {bucket!r}")
        prefix = prefix.strip("/")
        if prefix:
            _check_prefix(prefix)
        if addressing_style not in (None, "auto", "path", "virtual"):
            raise StorageError(
                f"addressing_style must be auto, path or virtual: {addressing_style}"
            )
        self.bucket = bucket
        self.prefix = prefix
        self._url = url or f"s3://{bucket}/{prefix}"
        self._endpoint_url = (
            endpoint_url
            or os.environ.get("STORAGE_S3_ENDPOINT_URL")
            or os.environ.get("AWS_ENDPOINT_URL")
            or None
        )
        self._region_name = region_name
        self._credentials = {
            "aws_access_key_id": aws_access_key_id,
            "aws_secret_access_key": aws_secret_access_key,
            "aws_session_token": aws_session_token,
        }
        # S3-compatible servers on a plain host:port rarely do virtual-host buckets.
        self._addressing_style = addressing_style or ("path" if self._endpoint_url else "auto")
        self._extra_config = config
        self._client: Any = None
        self._client_lock = threading.Lock()

    def __repr__(self) -> str:  # never the credentials
        return f"S3Storage({self._url!r}, endpoint_url={self._endpoint_url!r})"

    @property
    def url(self) -> str:
        return self._url

    @property
    def endpoint_url(self) -> str | None:
        return self._endpoint_url

    @property
    def client(self) -> Any:
        """The boto3 S3 client, created on first use."""
        if self._client is None:
            with self._client_lock:
                if self._client is None:
                    self._client = self._make_client()
        return self._client

    def _make_client(self) -> Any:
        try:
            import boto3
            from botocore.config import Config
        except ImportError as exc:  # pragma: no cover - boto3 is in requirements.txt
            raise StorageError("STORAGE_URL s3://… needs boto3 installed") from exc
        config = Config(
            connect_timeout=10,
            read_timeout=60,
            retries={"max_attempts": 5, "mode": "standard"},
            s3={"addressing_style": self._addressing_style},
        )
        if self._extra_config is not None:
            config = config.merge(self._extra_config)
        try:
            session = boto3.session.Session(
                region_name=self._region_name,
                **{k: v for k, v in self._credentials.items() if v is not None},
            )
            return session.client("s3", endpoint_url=self._endpoint_url, config=config)
        except Exception as exc:
            raise StorageError(f"cannot create the S3 client for {self._url}: {exc}") from exc

    def _full(self, key: str) -> str:
        key = _check_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    def presigned_url(self, key: str, expires_s: int, content_type: str | None = None) -> str:
        """A GET URL for `key` that works without credentials for `expires_s` seconds
        (SigV4 query signature; no request is made)."""
        params: dict[str, Any] = {"Bucket": self.bucket, "Key": self._full(key)}
        if content_type:
            params["ResponseContentType"] = content_type
        try:
            url: str = self.client.generate_presigned_url(
                "get_object", Params=params, ExpiresIn=int(expires_s)
            )
        except Exception as exc:
            raise StorageError(f"cannot presign {key}: {exc}") from exc
        return url

    def _call(self, op: str, key: str, **kwargs: Any) -> Any:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return getattr(self.client, op)(Bucket=self.bucket, Key=self._full(key), **kwargs)
        except ClientError as exc:
            code = str(exc.response.get("Error", {}).get("Code", ""))
            if code in ("NoSuchKey", "404", "NotFound"):
                raise StorageKeyNotFound(key) from None
            if code == "InvalidRange":
                raise _S3InvalidRange(key) from exc
            raise StorageError(f"S3 {op} {key!r} failed: {code or exc}") from exc
        except BotoCoreError as exc:
            raise StorageError(f"S3 {op} {key!r} failed: {exc}") from exc

    def put(self, key: str, data: bytes) -> None:
        self._call("put_object", key, Body=_check_data(data))

    def put_file(self, key: str, path: Path) -> None:
        from boto3.exceptions import S3UploadFailedError
        from botocore.exceptions import BotoCoreError, ClientError

        source = _check_source(path)
        full = self._full(key)
        try:
            # Multipart above the transfer threshold; the object appears only on completion.
            self.client.upload_file(str(source), self.bucket, full)
        except (S3UploadFailedError, ClientError, BotoCoreError, OSError) as exc:
            raise StorageError(f"S3 upload of {key!r} failed: {exc}") from exc

    def get(self, key: str) -> bytes:
        response = self._call("get_object", key)
        return self._read_body(key, response)

    def get_range(self, key: str, start: int, end: int) -> bytes:
        _check_range(start, end)
        try:
            response = self._call("get_object", key, Range=f"bytes={start}-{end}")
        except _S3InvalidRange:
            raise StorageRangeNotSatisfiable(key, start, self.size(key)) from None
        return self._read_body(key, response)

    @staticmethod
    def _read_body(key: str, response: dict[str, Any]) -> bytes:
        from botocore.exceptions import BotoCoreError

        body = response["Body"]
        try:
            return body.read()
        except (BotoCoreError, OSError) as exc:
            raise StorageError(f"S3 read of {key!r} failed: {exc}") from exc
        finally:
            body.close()

    def size(self, key: str) -> int:
        return int(self._call("head_object", key)["ContentLength"])

    def exists(self, key: str) -> bool:
        try:
            self._call("head_object", key)
        except StorageKeyNotFound:
            return False
        return True

    def delete(self, key: str) -> None:
        self._call("delete_object", key)  # S3 deletes are idempotent already

    def keys(self, prefix: str = "") -> Iterator[str]:
        from botocore.exceptions import BotoCoreError, ClientError

        prefix = _check_prefix(prefix)
        base = f"{self.prefix}/" if self.prefix else ""
        paginator = self.client.get_paginator("list_objects_v2")
        pages = paginator.paginate(
            Bucket=self.bucket,
            Prefix=base + prefix,
            PaginationConfig={"PageSize": self.list_page_size},
        )
        try:
            for page in pages:
                for item in page.get("Contents", ()):
                    yield item["Key"][len(base) :]
        except (ClientError, BotoCoreError) as exc:
            raise StorageError(f"S3 listing of {prefix!r} failed: {exc}") from exc

    def local_path(self, key: str) -> None:
        _check_key(key)
        return None

    def modified_at(self, key: str) -> datetime:
        modified = self._call("head_object", key)["LastModified"]
        return modified.astimezone(UTC)


# --------------------------------------------------------------------------- factory


def storage_from_url(url: str, **options: Any) -> Storage:
    """The backend a STORAGE_URL names. `options` are the backend's keyword arguments
    (for S3: endpoint_url, region_name, aws_access_key_id, …, config); S3 query
    parameters `endpoint_url`, `region` and `addressing_style` are also accepted."""
    if not isinstance(url, str) or "://" not in url:
        raise StorageError(f"STORAGE_URL must look like scheme://…, got {url!r}")
    parts = urlsplit(url)
    if parts.username or parts.password:
        raise StorageError("STORAGE_URL must not carry credentials; use the environment")
    scheme = parts.scheme.lower()
    query = dict(parse_qsl(parts.query, keep_blank_values=True))

    if scheme == "file":
        if parts.netloc not in ("", "localhost") or query or parts.fragment:
            raise StorageError(f"file STORAGE_URL must be file:///absolute/path, got {url!r}")
        _refuse_options(options, allowed=(), scheme="file")
        return LocalStorage(Path(unquote(parts.path)), url=url)

    if scheme == "memory":
        _refuse_options(options, allowed=(), scheme="memory")
        return MemoryStorage(url=url)

    if scheme == "s3":
        renames = {
            "endpoint_url": "endpoint_url",
            "region": "region_name",
            "region_name": "region_name",
            "addressing_style": "addressing_style",
        }
        unknown = set(query) - set(renames)
        if unknown:
            raise StorageError(f"unknown s3 STORAGE_URL parameters: {sorted(unknown)}")
        kwargs: dict[str, Any] = {renames[k]: v for k, v in query.items() if v}
        _refuse_options(
            options,
            allowed=(
                "endpoint_url",
                "region_name",
                "aws_access_key_id",
                "aws_secret_access_key",
                "aws_session_token",
                "addressing_style",
                "config",
            ),
            scheme="s3",
        )
        kwargs.update(options)
        return S3Storage(parts.netloc, unquote(parts.path), url=url, **kwargs)

    raise StorageError(f"unsupported STORAGE_URL scheme {scheme!r} (file, s3 or memory)")


def _refuse_options(options: dict[str, Any], *, allowed: tuple[str, ...], scheme: str) -> None:
    unknown = set(options) - set(allowed)
    if unknown:
        raise StorageError(f"unknown options for {scheme} storage: {sorted(unknown)}")
