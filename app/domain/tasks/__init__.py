"""Task plugins: the registry of human-centred interactive tasks.

The framework is task-agnostic (FRAMEWORK.md); fist-bump is built in. Another lab adds a task
in one module of its own, without touching the core:

1. Write ``mylab/handshake.py`` that builds a :class:`Task` (``app.domain.tasks.base``): its
   observation columns and window, its joints with limits, ``steps`` and ``step_period``, and
   its candidate HBFs and RBFs as :class:`FeatureDef` objects. Each feature's ``compute`` is a
   pure function ``(arrays, params) -> FeatureValue``; it may reuse
   :func:`app.domain.segmentation.segment` with its own ``SegmentationParams``.
2. At the end of that module call ``register_task(HANDSHAKE)``.
3. Import the module once at start-up (e.g. from the app's settings). From then on
   ``get_task("handshake")`` works everywhere, and ``compute_hbfs`` / ``compute_rbfs`` /
   ``manipulation_check`` in :mod:`app.domain.features` use its features.

``tests/test_tasks.py`` registers such a toy task to prove it, and ``tests/test_second_task.py``
declares a high-five (its own features, episode length and step period) and runs it through the
control loop with the simulated Pepper, the segmentation, the feature extraction and BC. The
task's ``steps``, ``step_period`` and ``window`` are the one statement of those numbers: the
controller, the study configuration and the BC code read them from the task (fist-bump:
``FISTBUMP.steps`` and so on), and a BC policy's layout and joint limits come from
``PolicyConfig.for_task``.
"""

from __future__ import annotations

from app.domain.tasks.base import FeatureDef, FeatureValue, JointSpec, Task

_REGISTRY: dict[str, Task] = {}


def register_task(task: Task, *, replace: bool = False) -> Task:
    """Make ``task`` available under ``task.name``; re-registering a name needs ``replace``."""
    if not isinstance(task, Task):
        raise TypeError(f"register_task expects a Task, got {type(task).__name__}")
    if task.name in _REGISTRY and _REGISTRY[task.name] is not task and not replace:
        raise ValueError(f"a task named {task.name!r} is already registered")
    _REGISTRY[task.name] = task
    return task


def unregister_task(name: str) -> None:
    _REGISTRY.pop(name, None)


def get_task(name: str | Task) -> Task:
    if isinstance(name, Task):
        return name
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; registered: {sorted(_REGISTRY)}") from None


def list_tasks() -> list[str]:
    return sorted(_REGISTRY)


# The built-in task registers itself here, after the registry exists.
from app.domain.tasks.fistbump import FISTBUMP  # noqa: E402

register_task(FISTBUMP)

__all__ = [
    "FISTBUMP",
    "FeatureDef",
    "FeatureValue",
    "JointSpec",
    "Task",
    "get_task",
    "list_tasks",
    "register_task",
    "unregister_task",
]
