"""What the commands share: task parsing, turning expected errors into one-line messages, lazy choices."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import click

#: Errors a command reports as one line (``Error: ...``) instead of a traceback: they say what to do.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, ImportError, FloatingPointError)


def user_errors(function: Callable[..., Any]) -> Callable[..., Any]:
    """Run a command body; an expected error becomes a ``click.ClickException`` with its message."""

    @functools.wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return function(*args, **kwargs)
        except click.ClickException:
            raise
        except USER_ERRORS as exc:
            raise click.ClickException(str(exc)) from exc

    return wrapper


def parse_task_option(task: str) -> tuple[str, str]:
    """``DOMAIN-TASK`` to ``(domain, task)``, or a usage error naming ``--task``."""
    from sb3_vpcpm.envs import parse_task

    try:
        return parse_task(task)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--task") from exc


class LazyChoice(click.Choice):
    """A ``click.Choice`` whose choices are computed when first needed (so ``--help`` of another command, or
    importing the CLI, does not import what defines them)."""

    def __init__(self, load: Callable[[], Sequence[str]], case_sensitive: bool = True) -> None:
        self._load, self._choices, self.case_sensitive = load, None, case_sensitive

    @property
    def choices(self) -> Sequence[str]:  # type: ignore[override]
        if self._choices is None:
            self._choices = tuple(self._load())
        return self._choices


def encoder_spec(value: str) -> str | None:
    """``--encoder none`` (or ``scratch``) is a randomly initialised encoder."""
    return None if value.lower() in ("none", "scratch", "") else value
