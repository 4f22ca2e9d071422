"""Settings, read from the environment with the prefix ``APP_`` (or a ``.env`` file).

Every field here is documented in docs/reference.md's configuration table; a test fails when one
is not.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import secrets
from functools import lru_cache
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ROOT = Path(__file__).resolve().parents[1]
MIN_SECRET_BYTES = 32
SECRET_FILE = "secret_key"
log = logging.getLogger("app.config")


def load_or_create_secret(data_dir: Path) -> str:
    """The secret kept in the data folder, created (random, mode 0600) on first use.

    No usable default ships with the code: a cookie signed with a public string would be an
    admin login on every lab network that runs the quick start. Several servers that share
    logins need one secret: set APP_SECRET_KEY on each, or share the data folder.
    """
    path = Path(data_dir) / SECRET_FILE
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        key = secrets.token_urlsafe(48)
        try:
            # O_EXCL: two processes starting at once (server and controller) keep one secret.
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            return load_or_create_secret(data_dir)
        with os.fdopen(fd, "w") as f:
            f.write(key + "\n")
        log.info("event=secret_created path=%s", path)
        return key
    if path.stat().st_mode & 0o077:
        os.chmod(path, 0o600)
        log.warning("event=secret_mode_fixed path=%s (was readable by others; now 0600)", path)
    if len(text.encode()) < MIN_SECRET_BYTES:
        raise ValueError(f"{path}: the secret is shorter than {MIN_SECRET_BYTES} bytes")
    return text


# Addresses that mean "every interface" to a server socket, never one a browser can open.
WILDCARD_HOSTS = frozenset({"0.0.0.0", "::", "[::]", ""})


def url_host(host: str) -> str:
    """HOST as it goes into a URL: an IPv6 address in brackets."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def check_public_url(value: str) -> str:
    """APP_PUBLIC_URL as http(s)://HOST[:PORT] without a trailing slash; empty stays empty.

    A path would make every tablet link point outside the app's routes, which are at the root.
    """
    value = value.strip()
    if not value:
        return ""
    why = (
        f"APP_PUBLIC_URL must be http://HOST[:PORT] or https://HOST[:PORT] with no path, "
        f"query or user, not {value!r}"
    )
    try:
        parts = urlsplit(value)
        port = parts.port  # ValueError when it is not a number in 0..65535
    except ValueError:
        raise ValueError(why) from None
    if (
        parts.scheme not in ("http", "https")
        or not parts.hostname
        or parts.path not in ("", "/")
        or parts.query
        or parts.fragment
        or "@" in parts.netloc
        or port == 0
    ):
        raise ValueError(why)
    if parts.hostname in WILDCARD_HOSTS:
        raise ValueError(
            f"APP_PUBLIC_URL names {parts.hostname}, where a server listens, not an address a "
            "tablet can open: give this machine's address on the lab network"
        )
    return f"{parts.scheme}://{parts.netloc}"


def is_loopback_url(url: str) -> bool:
    """The link names this machine's loopback interface (127.x, ::1, localhost): a tablet, a
    separate device, would reach itself there, not this server."""
    host = (urlsplit(url).hostname or "").rstrip(".").lower()
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def default_training_jobs() -> int:
    """One training job per core this process may use, less one for the server; at least 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, cores - 1)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="APP_", env_file=".env", extra="ignore")

    env: str = Field("dev", description="dev | test | production; production refuses dev defaults")
    database_url: str = Field(
        f"sqlite:///{ROOT / 'var' / 'app.db'}",
        description="SQLAlchemy URL: sqlite:///PATH or postgresql+psycopg://USER@HOST:PORT/DB",
    )
    secret_key: str = Field(
        "",
        description=(
            "signs tablet tokens, CSRF tokens and controller commands; at least 32 bytes. "
            "Unset: a random one is created in APP_DATA_DIR/secret_key (mode 0600) on first run"
        ),
    )
    host: str = Field("127.0.0.1", description="address `python -m app serve` binds to")
    port: int = Field(8000, description="port `python -m app serve` binds to")
    data_dir: Path = Field(ROOT / "var", description="folder for models, exports and job files")
    demo_archive: Path = Field(
        ROOT / "demo" / "process-oriented-framework-data.tar.xz",
        description="compressed published data set that `make run` loads into an empty database",
    )
    sqlite_busy_timeout_ms: int = Field(
        30000, description="how long a SQLite writer waits for the single write lock"
    )
    page_size_max: int = Field(500, description="largest page size the list APIs accept")
    max_training_jobs: int = Field(
        default_factory=default_training_jobs,
        ge=1,
        description="training jobs running at once; more wait in the queue (default: cores - 1)",
    )
    max_jobs_per_user: int = Field(
        3, ge=1, description="queued + running training jobs one user may have (more: 429)"
    )
    controller_url: str = Field(
        "http://127.0.0.1:8001", description="the controller process the session runner drives"
    )
    public_url: str = Field(
        "",
        description=(
            "the web app's address as a tablet on the lab network reaches it: the tablet link and "
            "its QR code use it (and the controller links to it); http(s)://HOST[:PORT], no path. "
            "Unset: the address the experimenter's browser used"
        ),
    )
    session_idle_minutes: float = Field(
        120, gt=0, description="a login session ends after this long without a request"
    )
    session_hours: float = Field(12, gt=0, description="a login session ends this long after login")
    trusted_proxies: str = Field(
        "",
        description=(
            "comma-separated addresses of reverse proxies whose X-Forwarded-For/-Proto are "
            "believed (empty: none; the socket's address is the client)"
        ),
    )
    log_level: str = Field("info", description="debug | info | warning | error")
    pose_model: Literal["lite", "full", "heavy"] = Field(
        "full",
        description=(
            "pose model the controller loads for --pose camera, video and browser: "
            "build/pose_landmarker_<name>.task, built by scripts/build_pose_model.py --model NAME"
        ),
    )

    @field_validator("public_url")
    @classmethod
    def _public_url(cls, value: str) -> str:
        return check_public_url(value)

    @property
    def web_url(self) -> str:
        """The web app's address for links built outside a request (the controller's pages,
        the first-run box): APP_PUBLIC_URL, else where `serve` listens on this machine."""
        if self.public_url:
            return self.public_url
        host = "127.0.0.1" if self.host in WILDCARD_HOSTS else self.host
        return f"http://{url_host(host)}:{self.port}"

    @model_validator(mode="after")
    def _refuse_dev_defaults(self) -> Settings:
        if self.env not in {"dev", "test", "production"}:
            raise ValueError(f"APP_ENV must be dev, test or production, not {self.env!r}")
        if not self.secret_key:
            self.secret_key = load_or_create_secret(self.data_dir)
        elif len(self.secret_key.encode()) < MIN_SECRET_BYTES and self.env != "test":
            raise ValueError(
                f"APP_SECRET_KEY must be at least {MIN_SECRET_BYTES} bytes "
                f"(got {len(self.secret_key.encode())}); unset it to have one generated"
            )
        return self


@lru_cache
def get_settings() -> Settings:
    return Settings()
