"""Every setting is documented in the README, and production refuses dev defaults."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.config import ROOT, Settings


def test_every_setting_is_documented_in_the_readme():
    readme = (ROOT / "README.md").read_text()
    missing = [
        f"APP_{name.upper()}"
        for name in Settings.model_fields
        if f"`APP_{name.upper()}`" not in readme
    ]
    assert missing == [], f"settings missing from README.md's configuration table: {missing}"


def test_production_refuses_the_default_secret():
    with pytest.raises(ValidationError, match="APP_SECRET_KEY must be set"):
        Settings(env="production")
    assert Settings(env="production", secret_key="s3cret-for-real").env == "production"


def test_unknown_env_is_refused():
    with pytest.raises(ValidationError, match="APP_ENV must be dev, test or production"):
        Settings(env="staging")


def test_bad_settings_exit_2_with_one_line(monkeypatch, capsys):
    from app.cli import main
    from app.config import get_settings

    monkeypatch.setenv("APP_ENV", "production")
    get_settings.cache_clear()
    try:
        assert main(["migrate"]) == 2
    finally:
        get_settings.cache_clear()
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "APP_SECRET_KEY must be set" in err
