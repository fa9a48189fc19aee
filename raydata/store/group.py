"""Opening zarr groups at any URL (local paths, ``s3://`` and other fsspec URLs), and walking their arrays.

Object storage is reached through fsspec (``s3fs`` for ``s3://``, from ``raydata[s3]``). Endpoint and
credentials come from ``storage_options`` (``--storage-option KEY=VALUE`` on the command line) or from
the standard AWS environment variables (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_DEFAULT_REGION``), which botocore reads itself.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from typing import Any, Literal

import zarr

from raydata.errors import StoreError
from raydata.urls import is_local, scheme

#: URL schemes served by s3fs.
S3_SCHEMES = ("s3", "s3a")

# (url's bucket, options) already checked by this process: a DataLoader worker opening a reader
# per batch must not pay a round trip each time.
_checked: set[str] = set()


def parse_storage_options(pairs: Iterable[str]) -> dict[str, Any]:
    """``["endpoint_url=http://h:9000", 'client_kwargs={"region_name": "eu"}', "anon=true"]`` -> a dict.

    Values are read as JSON when they parse (numbers, booleans, objects), else kept as strings.

    >>> parse_storage_options(["endpoint_url=http://127.0.0.1:9000", "anon=true",
    ...                        'config_kwargs={"connect_timeout": 2}'])
    {'endpoint_url': 'http://127.0.0.1:9000', 'anon': True, 'config_kwargs': {'connect_timeout': 2}}
    >>> parse_storage_options(["endpoint_url"])
    Traceback (most recent call last):
    ...
    raydata.errors.StoreError: storage option 'endpoint_url': expected KEY=VALUE, e.g.
    endpoint_url=http://127.0.0.1:9000
    """
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise StoreError(f"storage option {pair!r}: expected KEY=VALUE, e.g. endpoint_url=http://127.0.0.1:9000")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def redacted(storage_options: dict[str, Any] | None) -> dict[str, Any]:
    """``storage_options`` with credentials replaced, for what is written to disk (configs, logs).

    >>> redacted({"endpoint_url": "http://h:9000", "key": "AKIA", "client_kwargs": {"aws_secret_access_key": "s"}})
    {'endpoint_url': 'http://h:9000', 'key': '<redacted>', 'client_kwargs': {'aws_secret_access_key': '<redacted>'}}
    """
    def secret(name: str) -> bool:
        n = name.lower()
        return n in ("key", "username",
                     "user") or any(w in n for w in ("secret", "token", "password", "access_key", "credential"))

    def walk(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: "<redacted>" if isinstance(k, str) and secret(k) else walk(v) for k, v in value.items()}
        return value

    redacted: dict[str, Any] = walk(dict(storage_options or {}))
    return redacted


def _s3fs() -> Any:
    from raydata.optional import require_package

    return require_package("s3fs", "s3", "reading and writing s3:// stores")


def check_reachable(url: str, storage_options: dict[str, Any] | None = None) -> None:
    """Fail fast, in one line, when an ``s3://`` store's endpoint, credentials or bucket are wrong.

    One HEAD of the bucket with a single connection attempt: botocore's own retries would make a
    closed port or a dead host take tens of seconds before saying anything. Access denied to the
    bucket itself is let through, since credentials may allow objects but not the bucket listing.
    """
    if scheme(url) not in S3_SCHEMES:
        return
    env = sorted((k, v) for k, v in os.environ.items() if k.startswith("AWS_"))  # credentials may come from here
    key = json.dumps([url.split("://", 1)[1].split("/", 1)[0], storage_options or {}, env], sort_keys=True, default=str)
    if key in _checked:
        return
    s3fs = _s3fs()
    import botocore.exceptions as bx

    check_s3_options(url, s3fs, storage_options or {})
    opts = dict(storage_options or {})
    config = dict(opts.pop("config_kwargs", None) or {})
    config.setdefault("connect_timeout", 5)
    config["retries"] = {"max_attempts": 1}
    try:
        fs = s3fs.S3FileSystem(**opts, config_kwargs=config, skip_instance_cache=True)
    except (TypeError, ValueError, KeyError) as exc:
        raise StoreError(f"{url}: bad storage options {sorted(storage_options or {})}: {exc}") from None
    fs.retries = 1
    bucket = url.split("://", 1)[1].split("/", 1)[0]
    endpoint = opts.get("endpoint_url") or (opts.get("client_kwargs") or {}).get("endpoint_url") \
        or os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or "AWS S3"
    try:
        fs.call_s3("head_bucket", Bucket=bucket)
    except bx.NoCredentialsError:
        raise StoreError(f"{url}: no credentials for the object store; set AWS_ACCESS_KEY_ID and "
                         "AWS_SECRET_ACCESS_KEY, "
                         "pass --storage-option key=... --storage-option secret=..., or anon=true for a public "
                         "bucket") from None
    except (bx.EndpointConnectionError, bx.ConnectTimeoutError, bx.ReadTimeoutError, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise StoreError(f"{url}: bucket {bucket!r} does not exist at {endpoint}") from None
        if isinstance(exc, PermissionError):
            _checked.add(key)
            return
        raise StoreError(f"{url}: cannot reach the object store at {endpoint} ({type(exc).__name__}); "
                         "check --storage-option endpoint_url=... or AWS_ENDPOINT_URL") from None
    except bx.BotoCoreError as exc:
        raise StoreError(f"{url}: object store error at {endpoint}: {exc}") from None
    except (TypeError, ValueError, AttributeError, KeyError) as exc:  # an option botocore takes apart only now
        raise StoreError(f"{url}: bad storage options {sorted(storage_options or {})}: "
                         f"{type(exc).__name__}: {str(exc)[:160]}") from None
    _checked.add(key)


#: Options s3fs passes on to fsspec's instance cache and to aiobotocore's session, not named in its signature.
_S3_PASSED_ON = ("use_listings_cache", "listings_expiry_time", "max_paths", "skip_instance_cache", "batch_size",
                 "session_vars", "event_hooks", "include_builtin_handlers", "profile")
#: Options whose value s3fs unpacks as a mapping.
_S3_MAPPINGS = ("client_kwargs", "config_kwargs", "s3_additional_kwargs")


def check_s3_options(url: str, s3fs: Any, options: dict[str, Any]) -> None:
    """Refuse, in one line, a ``--storage-option`` s3fs does not take (it would reach aiobotocore's
    session as a keyword and fail there as a TypeError) or a mapping option given a plain value."""
    import inspect

    named = [p for p in inspect.signature(s3fs.S3FileSystem.__init__).parameters
             if p not in ("self", "kwargs", "args")]
    known = set(named) | set(_S3_PASSED_ON)
    unknown = sorted(k for k in options if k not in known)
    if unknown:
        raise StoreError(f"{url}: unknown storage option {unknown[0]!r} for s3://; s3fs takes "
                         f"{', '.join(sorted(set(named) - {'asynchronous', 'loop', 'session'}))}")
    for name in _S3_MAPPINGS:
        if name in options and not isinstance(options[name], (dict, type(None))):
            raise StoreError(f"{url}: storage option {name}={options[name]!r} must be a JSON object, e.g. "
                             f"{name}='{{\"region_name\": \"eu-west-1\"}}'")


def _prepare(url: str, storage_options: dict[str, Any] | None) -> bool:
    """Whether ``url`` is local; a remote one is checked reachable (one quick request) and its
    filesystem package present, so zarr's own slow retries and import errors never reach the user."""
    if is_local(url):
        return True
    check_reachable(url, storage_options)
    if scheme(url) in S3_SCHEMES:
        _s3fs()
    return False


def open_group(url: str | os.PathLike[str], mode: Literal["r", "r+"],
               storage_options: dict[str, Any] | None = None) -> zarr.Group:
    """Open a zarr v3 group at a local path or any fsspec URL (``memory://``, ``s3://``...)."""
    url = str(url)
    local = _prepare(url, storage_options)
    try:
        return zarr.open_group(store=url, mode=mode, storage_options=None if local else storage_options, zarr_format=3)
    except FileNotFoundError as exc:
        raise StoreError(f"{url}: no zarr store here") from exc
    except PermissionError as exc:
        raise StoreError(f"{url}: access denied ({exc})") from None
    except (ValueError, TypeError) as exc:
        raise StoreError(f"{url}: cannot open as a zarr v3 group: {exc}") from exc
    except ImportError as exc:
        # fsspec names the package a protocol needs (gcsfs, adlfs...).
        raise StoreError(f"{url}: {exc}") from None


def create_group(url: str | os.PathLike[str], attributes: dict[str, Any],
                 storage_options: dict[str, Any] | None = None) -> zarr.Group:
    """Create a zarr v3 group with ``attributes`` at ``url``, metadata and attributes in one write."""
    url = str(url)
    local = _prepare(url, storage_options)
    try:
        return zarr.create_group(store=url, attributes=attributes, storage_options=None if local else storage_options,
                                 zarr_format=3)
    except PermissionError as exc:
        raise StoreError(f"{url}: access denied ({exc})") from None
    except (OSError, ValueError, TypeError) as exc:
        raise StoreError(f"{url}: cannot create a zarr v3 group: {exc}") from exc
    except ImportError as exc:
        raise StoreError(f"{url}: {exc}") from None


def walk_arrays(group: zarr.Group) -> list[zarr.Array[Any]]:
    """Every array below ``group``, depth first."""
    out = [array for _, array in group.arrays()]
    for _, sub in group.groups():
        out.extend(walk_arrays(sub))
    return out


def array_at(group: zarr.Group, path: str) -> zarr.Array[Any]:
    """``group[path]``, which the store's layout says is an array (a group there is damage)."""
    node = group[path]
    if not isinstance(node, zarr.Array):
        raise StoreError(f"{path} is a group, not an array; run `raydata validate`")
    return node
