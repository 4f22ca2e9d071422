"""Loading a stored BC model: the file its database row names, checked against the sha256
recorded at training time, so a run never drives the robot with a file that changed."""

from __future__ import annotations

import hashlib
from pathlib import Path

from app.bc.policy import LoadedPolicy, load_policy
from app.storage.db import Database
from app.storage.models import BCModel


class ModelError(ValueError):
    """The model cannot be loaded; the message says why."""


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def model_path(row: BCModel) -> Path:
    return Path(row.path)


def load_model(db: Database, model_id: int) -> LoadedPolicy:
    with db.read() as s:
        row = s.get(BCModel, model_id)
        if row is None:
            raise ModelError(f"model {model_id} not found")
        path = model_path(row)
        digest = row.file_sha256
    if not path.is_file():
        raise ModelError(f"model {model_id}: file {path} missing")
    if file_sha256(path) != digest:
        raise ModelError(f"model {model_id}: file {path} does not match its sha256")
    return load_policy(path)
