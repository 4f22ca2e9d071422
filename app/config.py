"""Settings, read from the environment with the prefix ``APP_`` (or a ``.env`` file).

Every field here is documented in README.md's configuration table; a test fails when one is not.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ROOT = Path(__file__).resolve().parents[1]
DEV_SECRET = "dev-secret-change-me"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="APP_", env_file=".env", extra="ignore")

    env: str = Field("dev", description="dev | test | production; production refuses dev defaults")
    database_url: str = Field(
        f"sqlite:///{ROOT / 'var' / 'app.db'}",
        description="SQLAlchemy URL: sqlite:///PATH or postgresql+psycopg://USER@HOST:PORT/DB",
    )
    secret_key: str = Field(DEV_SECRET, description="signs session cookies and tablet tokens")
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
    controller_url: str = Field(
        "http://127.0.0.1:8001", description="the controller process the session runner drives"
    )
    log_level: str = Field("info", description="debug | info | warning | error")

    @model_validator(mode="after")
    def _refuse_dev_defaults(self) -> Settings:
        if self.env not in {"dev", "test", "production"}:
            raise ValueError(f"APP_ENV must be dev, test or production, not {self.env!r}")
        if self.env == "production" and self.secret_key == DEV_SECRET:
            raise ValueError("APP_SECRET_KEY must be set to a non-default value in production")
        return self


@lru_cache
def get_settings() -> Settings:
    return Settings()
