"""What the commands share: task parsing, turning expected errors into one-line messages, lazy choices."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import click

#: The environment variable of ``sb3-vpcpm --debug``: errors keep their tracebacks.
DEBUG_ENV = "SB3_VPCPM_DEBUG"


def debugging() -> bool:
    """Whether ``sb3-vpcpm --debug`` (or ``SB3_VPCPM_DEBUG=1``) asks for tracebacks."""
    context = click.get_current_context(silent=True)
    return bool(context and context.find_root().params.get("debug"))


def user_errors(function: Callable[..., Any]) -> Callable[..., Any]:
    """Run a command body; an :class:`~sb3_vpcpm.errors.VPCPMError` (the errors whose messages say what to do) and
    an operating-system error about a file (``[Errno 13] Permission denied: 'out'``, a full disk) become a one-line
    ``Error: ...``, the traceback shown under ``--debug``; anything else, a bug included, keeps its traceback."""

    @functools.wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from sb3_vpcpm.errors import VPCPMError

        try:
            return function(*args, **kwargs)
        except (VPCPMError, OSError) as exc:
            if debugging() or (not isinstance(exc, VPCPMError) and (exc.errno is None or exc.filename is None)):
                raise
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
