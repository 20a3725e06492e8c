"""The storage contract, run against every backend, then what only one backend promises."""

from __future__ import annotations

import hashlib
import os
import stat
import threading
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from services.photos.storage import (
    LocalStorage,
    MemoryStorage,
    S3Storage,
    Storage,
    StorageError,
    StorageKeyNotFound,
    StorageRangeNotSatisfiable,
    content_key,
    storage_from_url,
)

DIGEST = hashlib.sha256(b"a field photo").hexdigest()
BAD_KEYS = [
    "",
    "../x",
    "a/../../x",
    "/etc/passwd",
    "a\\b",
    "a\x00b",
    "a//b",
    "./a",
    "a/",
    "a\nb",
    "x.tmp-0123456789abcdef",
]


# --------------------------------------------------------------------------- contract


def test_backend_satisfies_the_protocol(storage: Storage) -> None:
    assert isinstance(storage, Storage)


def test_put_then_get_round_trips(storage: Storage) -> None:
    storage.put("photos/a.jpg", b"\xff\xd8jpeg bytes\x00\xff")
    storage.put("photos/b.jpg", bytearray(b"from a bytearray"))
    assert storage.get("photos/a.jpg") == b"\xff\xd8jpeg bytes\x00\xff"
    assert storage.get("photos/b.jpg") == b"from a bytearray"


def test_put_overwrites(storage: Storage) -> None:
    storage.put("k", b"first version, longer")
    storage.put("k", b"second")
    assert storage.get("k") == b"second"
    assert storage.size("k") == 6


def test_get_range_inclusive_like_http(storage: Storage) -> None:
    data = bytes(range(256)) * 4
    storage.put("r.bin", data)
    last = len(data) - 1
    assert storage.get_range("r.bin", 0, 0) == data[:1]
    assert storage.get_range("r.bin", last, last) == data[-1:]
    assert storage.get_range("r.bin", 10, 19) == data[10:20]
    assert storage.get_range("r.bin", 0, last) == data
    # HTTP clamps an end past the object; a start past it is unsatisfiable (416).
    assert storage.get_range("r.bin", 1000, 10**9) == data[1000:]
    with pytest.raises(StorageRangeNotSatisfiable):
        storage.get_range("r.bin", len(data), len(data) + 10)


@pytest.mark.parametrize(("start", "end"), [(-1, 3), (5, 4)])
def test_get_range_refuses_bad_bounds(storage: Storage, start: int, end: int) -> None:
    storage.put("r.bin", b"0123456789")
    with pytest.raises(StorageError):
        storage.get_range("r.bin", start, end)


def test_empty_object(storage: Storage) -> None:
    storage.put("empty", b"")
    assert storage.get("empty") == b""
    assert storage.size("empty") == 0
    assert storage.exists("empty")
    with pytest.raises(StorageRangeNotSatisfiable):
        storage.get_range("empty", 0, 0)


def test_size_and_exists(storage: Storage) -> None:
    assert not storage.exists("photos/x.jpg")
    storage.put("photos/x.jpg", b"12345")
    assert storage.exists("photos/x.jpg")
    assert storage.size("photos/x.jpg") == 5


def test_delete_is_idempotent(storage: Storage) -> None:
    storage.delete("never/stored")
    storage.put("d", b"x")
    storage.delete("d")
    storage.delete("d")
    assert not storage.exists("d")
    with pytest.raises(StorageKeyNotFound):
        storage.get("d")


def test_keys_lists_everything_under_a_string_prefix_in_order(storage: Storage) -> None:
    stored = ["photos/ab/cd/1.jpg", "photos/ab/ce/2.jpg", "photos/ab.txt", "thumbs/ab/3.jpg"]
    for key in stored:
        storage.put(key, b"x")
    assert list(storage.keys()) == sorted(stored)
    assert list(storage.keys("photos/")) == sorted(stored[:3])
    assert list(storage.keys("photos/ab/c")) == ["photos/ab/cd/1.jpg", "photos/ab/ce/2.jpg"]
    assert list(storage.keys("photos/ab")) == ["photos/ab.txt", *stored[:2]]
    assert list(storage.keys("thumbs/ab/3.jpg")) == ["thumbs/ab/3.jpg"]
    assert list(storage.keys("nothing/")) == []
    storage.delete("thumbs/ab/3.jpg")
    assert list(storage.keys("thumbs/")) == []


def test_missing_key_raises_key_not_found(storage: Storage) -> None:
    for call in (
        lambda: storage.get("no/such.jpg"),
        lambda: storage.get_range("no/such.jpg", 0, 1),
        lambda: storage.size("no/such.jpg"),
        lambda: storage.modified_at("no/such.jpg"),
    ):
        with pytest.raises(StorageKeyNotFound) as caught:
            call()
        assert isinstance(caught.value, KeyError)
        assert isinstance(caught.value, StorageError)
        assert caught.value.key == "no/such.jpg"


def test_a_prefix_is_not_an_object(storage: Storage) -> None:
    storage.put("dir/file", b"x")
    assert not storage.exists("dir")
    with pytest.raises(StorageKeyNotFound):
        storage.get("dir")
    storage.delete("dir")
    assert storage.get("dir/file") == b"x"


def test_modified_at_is_utc_aware_and_recent(storage: Storage) -> None:
    before = datetime.now(UTC)
    storage.put("m", b"x")
    modified = storage.modified_at("m")
    assert modified.tzinfo is not None
    assert modified.utcoffset() == timedelta(0)
    # S3 reports whole seconds; leave room for that and for clock granularity.
    assert before - timedelta(seconds=2) <= modified <= datetime.now(UTC) + timedelta(seconds=2)


def test_put_file_streams_a_big_file(storage: Storage, tmp_path: Path) -> None:
    # Above boto3's 8 MiB multipart threshold, so S3 exercises the multipart path too.
    source = tmp_path / "big.bin"
    chunk = os.urandom(1 << 20)
    source.write_bytes(chunk * 9 + b"tail")
    storage.put_file("photos/big.bin", source)
    assert storage.size("photos/big.bin") == 9 * (1 << 20) + 4
    assert storage.get_range("photos/big.bin", 9 * (1 << 20), 9 * (1 << 20) + 3) == b"tail"
    assert hashlib.sha256(storage.get("photos/big.bin")).digest() == (
        hashlib.sha256(source.read_bytes()).digest()
    )


def test_put_file_refuses_a_missing_source(storage: Storage, tmp_path: Path) -> None:
    with pytest.raises(StorageError):
        storage.put_file("k", tmp_path / "absent.jpg")
    assert not storage.exists("k")


@pytest.mark.parametrize("key", BAD_KEYS)
def test_bad_keys_are_refused_by_every_method(storage: Storage, key: str, tmp_path: Path) -> None:
    source = tmp_path / "src"
    source.write_bytes(b"x")
    for call in (
        lambda: storage.put(key, b"x"),
        lambda: storage.put_file(key, source),
        lambda: storage.get(key),
        lambda: storage.get_range(key, 0, 0),
        lambda: storage.size(key),
        lambda: storage.exists(key),
        lambda: storage.delete(key),
        lambda: storage.modified_at(key),
        lambda: storage.local_path(key),
    ):
        with pytest.raises(StorageError) as caught:
            call()
        assert not isinstance(caught.value, StorageKeyNotFound)
    assert list(storage.keys()) == []


@pytest.mark.parametrize("prefix", ["../", "/etc", "a\\b", "a//"])
def test_bad_prefixes_are_refused(storage: Storage, prefix: str) -> None:
    with pytest.raises(StorageError):
        list(storage.keys(prefix))


def test_non_bytes_data_is_refused(storage: Storage) -> None:
    with pytest.raises(StorageError):
        storage.put("k", "a str is not bytes")  # type: ignore[arg-type]


def test_url_is_the_one_it_was_made_from(storage: Storage) -> None:
    assert storage_from_url(storage.url).url == storage.url


def test_content_keys_work_on_every_backend(storage: Storage) -> None:
    key = content_key(DIGEST, "jpg")
    storage.put(key, b"photo")
    assert list(storage.keys("photos/")) == [key]


# --------------------------------------------------------------------------- content_key


def test_content_key_fans_out_two_levels() -> None:
    key = content_key(DIGEST, "jpg")
    assert key == f"photos/{DIGEST[:2]}/{DIGEST[2:4]}/{DIGEST}.jpg"
    assert key.count("/") == 3


def test_content_key_normalises_case_dot_and_prefix() -> None:
    assert content_key(DIGEST.upper(), ".JPG", prefix="thumbs/") == (
        f"thumbs/{DIGEST[:2]}/{DIGEST[2:4]}/{DIGEST}.jpg"
    )
    assert content_key(DIGEST, "", prefix="") == f"{DIGEST[:2]}/{DIGEST[2:4]}/{DIGEST}"


@pytest.mark.parametrize(
    ("digest", "ext", "prefix"),
    [
        ("abc", "jpg", "photos"),
        ("g" * 64, "jpg", "photos"),
        (DIGEST + "0", "jpg", "photos"),
        (DIGEST, "jp/g", "photos"),
        (DIGEST, "../x", "photos"),
        (DIGEST, "jpg", "../photos"),
        (DIGEST, "jpg", "/abs"),
    ],
)
def test_content_key_refuses_bad_parts(digest: str, ext: str, prefix: str) -> None:
    with pytest.raises(StorageError):
        content_key(digest, ext, prefix=prefix)


# --------------------------------------------------------------------------- storage_from_url


def test_file_url_makes_local_storage(tmp_path: Path) -> None:
    root = tmp_path / "instance" / "photos"
    storage = storage_from_url(f"file://{root}")
    assert isinstance(storage, LocalStorage)
    assert storage.root == root
    assert root.is_dir()
    assert storage.url == f"file://{root}"


def test_memory_url_makes_a_fresh_fake_each_time() -> None:
    first, second = storage_from_url("memory://"), storage_from_url("memory://")
    assert isinstance(first, MemoryStorage)
    first.put("k", b"x")
    assert not second.exists("k")


@pytest.mark.parametrize(
    "url",
    [
        "photos",
        "ftp://host/photos",
        "file://relative/photos",
        "file:///abs/photos?x=1",
        "s3://key:secret@bucket/prefix",
        "s3://bucket/prefix?endpoint=http://127.0.0.1:9",
        "s3://Not_A_Bucket/prefix",
        "s3:///prefix",
    ],
)
def test_bad_urls_are_refused(url: str) -> None:
    with pytest.raises(StorageError):
        storage_from_url(url)


def test_unknown_options_are_refused(tmp_path: Path) -> None:
    with pytest.raises(StorageError):
        storage_from_url(tmp_path.as_uri(), endpoint_url="http://127.0.0.1:9")
    with pytest.raises(StorageError):
        storage_from_url("s3://bucket/p", bucket_policy="public")


def test_s3_url_parameters(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("STORAGE_S3_ENDPOINT_URL", raising=False)
    monkeypatch.delenv("AWS_ENDPOINT_URL", raising=False)
    storage = storage_from_url("s3://bucket/a/b/?endpoint_url=http://127.0.0.1:9&region=eu-west-1")
    assert isinstance(storage, S3Storage)
    assert (storage.bucket, storage.prefix, storage.endpoint_url) == (
        "bucket",
        "a/b",
        "http://127.0.0.1:9",
    )
    assert storage.url == "s3://bucket/a/b/?endpoint_url=http://127.0.0.1:9&region=eu-west-1"
    assert "secret" not in repr(storage_from_url("s3://bucket", aws_secret_access_key="secret"))


def test_s3_endpoint_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:1")
    monkeypatch.delenv("STORAGE_S3_ENDPOINT_URL", raising=False)
    assert storage_from_url("s3://bucket").endpoint_url == "http://127.0.0.1:1"  # type: ignore[attr-defined]
    monkeypatch.setenv("STORAGE_S3_ENDPOINT_URL", "http://127.0.0.1:2")
    assert storage_from_url("s3://bucket").endpoint_url == "http://127.0.0.1:2"  # type: ignore[attr-defined]
    explicit = storage_from_url("s3://bucket?endpoint_url=http://127.0.0.1:3")
    assert explicit.endpoint_url == "http://127.0.0.1:3"  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- local disk


class _Crash(BaseException):
    """Stands in for the process dying: not an Exception, so no cleanup code catches it."""


def _all_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


@pytest.fixture
def local(tmp_path: Path) -> LocalStorage:
    return LocalStorage(tmp_path / "photos")


def test_local_put_leaves_no_temp_files(local: LocalStorage, tmp_path: Path) -> None:
    key = content_key(DIGEST, "jpg")
    local.put(key, b"photo")
    source = tmp_path / "src.jpg"
    source.write_bytes(b"other photo")
    local.put_file("photos/other.jpg", source)
    assert _all_files(local.root) == sorted(
        [local.root.joinpath(*key.split("/")), local.root / "photos" / "other.jpg"]
    )
    assert local.stale_temp_files(0) == []


def test_local_put_fsyncs_file_and_directory(
    local: LocalStorage, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[str] = []
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real_fsync(fd)

    local.put("warm/up", b"x")  # the fan-out directory exists now
    monkeypatch.setattr(os, "fsync", recording_fsync)
    local.put("warm/k", b"x")
    assert synced == ["file", "dir"]


def test_local_crash_before_rename_leaves_a_detectable_temp_file(
    local: LocalStorage, monkeypatch: pytest.MonkeyPatch
) -> None:
    local.put("photos/k.jpg", b"old")

    def crash(src: object, dst: object) -> None:
        raise _Crash

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(_Crash):
        local.put("photos/k.jpg", b"new, never published")
    with pytest.raises(_Crash):
        local.put("photos/fresh.jpg", b"never published")
    monkeypatch.undo()

    assert local.get("photos/k.jpg") == b"old"
    assert not local.exists("photos/fresh.jpg")
    assert list(local.keys()) == ["photos/k.jpg"]
    stale = local.stale_temp_files(0)
    assert len(stale) == 2
    assert {p.name.split(".tmp-")[0] for p in stale} == {"k.jpg", "fresh.jpg"}
    assert local.stale_temp_files(3600) == []  # young: maybe a writer still at work
    assert local.remove_stale_temp_files(0) == stale
    assert local.stale_temp_files(0) == []
    assert _all_files(local.root) == [local.root / "photos" / "k.jpg"]


def test_local_failed_rename_cleans_up(
    local: LocalStorage, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fail(src: object, dst: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(StorageError, match="No space left"):
        local.put("photos/k.jpg", b"data")
    monkeypatch.undo()
    assert not local.exists("photos/k.jpg")
    assert local.stale_temp_files(0) == []


def test_local_path_is_inside_the_root(local: LocalStorage) -> None:
    key = content_key(DIGEST, "jpg")
    local.put(key, b"photo")
    path = local.local_path(key)
    assert path.read_bytes() == b"photo"
    assert path.resolve().is_relative_to(local.root.resolve())
    with pytest.raises(StorageKeyNotFound):
        local.local_path("photos/absent.jpg")


def test_other_backends_have_no_local_path(tmp_path: Path) -> None:
    assert MemoryStorage().local_path("k") is None
    assert S3Storage("bucket").local_path("k") is None


def test_local_keys_skip_foreign_temp_files(local: LocalStorage) -> None:
    local.put("a/b", b"x")
    (local.root / "a" / "b.tmp-0123456789abcdef").write_bytes(b"partial")
    assert list(local.keys()) == ["a/b"]
    assert [p.name for p in local.stale_temp_files(0)] == ["b.tmp-0123456789abcdef"]


def test_local_refuses_a_relative_root() -> None:
    with pytest.raises(StorageError):
        LocalStorage("relative/photos")


def test_stale_temp_files_refuses_a_negative_age(local: LocalStorage) -> None:
    with pytest.raises(StorageError):
        local.stale_temp_files(-1)


# --------------------------------------------------------------------------- S3


def test_s3_objects_live_under_the_url_prefix(s3_url: str, s3_bucket: str) -> None:
    storage = storage_from_url(s3_url)
    assert isinstance(storage, S3Storage)
    storage.put("photos/k.jpg", b"x")
    listed = storage.client.list_objects_v2(Bucket=s3_bucket)["Contents"]
    assert [o["Key"] for o in listed] == ["site-root/photos/k.jpg"]


def test_s3_keys_paginate(s3_url: str) -> None:
    storage = storage_from_url(s3_url)
    assert isinstance(storage, S3Storage)
    storage.list_page_size = 3  # so 10 keys take 4 requests with continuation tokens
    wanted = [f"p/{i:04d}" for i in range(10)]
    for key in wanted:
        storage.client.put_object(Bucket=storage.bucket, Key=f"site-root/{key}", Body=b"")
    requests: list[object] = []
    storage.client.meta.events.register(
        "before-call.s3.ListObjectsV2", lambda **kw: requests.append(kw)
    )
    assert list(storage.keys("p/")) == wanted
    assert len(requests) == 4


def test_s3_client_is_lazy_and_shared_across_threads(s3_url: str) -> None:
    storage = storage_from_url(s3_url)
    assert isinstance(storage, S3Storage)
    assert storage._client is None
    clients: list[object] = []
    errors: list[BaseException] = []
    barrier = threading.Barrier(8)

    def work(i: int) -> None:
        try:
            barrier.wait()
            storage.put(f"t/{i}", str(i).encode())
            clients.append(storage.client)
        except BaseException as exc:  # noqa: BLE001  (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    assert len({id(c) for c in clients}) == 1
    assert sorted(storage.keys("t/")) == [f"t/{i}" for i in range(8)]


def test_s3_missing_bucket_is_a_storage_error_not_a_missing_key(
    s3_endpoint: str, aws_env: None
) -> None:
    storage = storage_from_url(f"s3://no-such-bucket-here?endpoint_url={s3_endpoint}")
    with pytest.raises(StorageError) as caught:
        storage.put("k", b"x")
    assert not isinstance(caught.value, StorageKeyNotFound)
