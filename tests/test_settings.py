"""Every setting is documented in docs/reference.md, and production refuses dev defaults."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.config import ROOT, Settings


def test_every_setting_is_documented_in_the_reference():
    readme = (ROOT / "docs" / "reference.md").read_text()
    missing = [
        f"APP_{name.upper()}"
        for name in Settings.model_fields
        if f"`APP_{name.upper()}`" not in readme
    ]
    assert missing == [], (
        f"settings missing from docs/reference.md's configuration table: {missing}"
    )


def test_a_short_secret_is_refused_outside_tests(tmp_path):
    with pytest.raises(ValidationError, match="APP_SECRET_KEY must be at least 32 bytes"):
        Settings(env="production", secret_key="x", data_dir=tmp_path)
    with pytest.raises(ValidationError, match="at least 32 bytes"):
        Settings(env="dev", secret_key="s3cret-for-real", data_dir=tmp_path)
    long = "k" * 32
    assert Settings(env="production", secret_key=long, data_dir=tmp_path).secret_key == long


def test_no_default_secret_one_is_created_in_the_data_folder(tmp_path, monkeypatch):
    import stat

    monkeypatch.delenv("APP_SECRET_KEY", raising=False)  # the suite's own is in the environment

    first = Settings(env="dev", data_dir=tmp_path / "var").secret_key
    path = tmp_path / "var" / "secret_key"
    assert len(first.encode()) >= 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    # Kept: the next start (and the controller beside the server) signs with the same one.
    assert Settings(env="production", data_dir=tmp_path / "var").secret_key == first
    # Another data folder, another secret: nothing public is shared between installations.
    assert Settings(env="dev", data_dir=tmp_path / "other").secret_key != first
    path.chmod(0o644)
    assert Settings(env="dev", data_dir=tmp_path / "var").secret_key == first
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    path.write_text("short\n")
    with pytest.raises(ValidationError, match="shorter than 32 bytes"):
        Settings(env="dev", data_dir=tmp_path / "var")


def test_unknown_env_is_refused():
    with pytest.raises(ValidationError, match="APP_ENV must be dev, test or production"):
        Settings(env="staging")


def test_bad_settings_exit_2_with_one_line(monkeypatch, capsys):
    from app.cli import main
    from app.config import get_settings

    monkeypatch.setenv("APP_ENV", "production")
    monkeypatch.setenv("APP_SECRET_KEY", "too-short")
    get_settings.cache_clear()
    try:
        assert main(["migrate"]) == 2
    finally:
        get_settings.cache_clear()
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "APP_SECRET_KEY must be at least 32 bytes" in err
