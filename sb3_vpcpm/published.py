"""Published returns to compare runs with: the paper's Table 2 and the state-based SAC reference.

The one place these numbers are written; ``sb3-vpcpm report`` (:func:`sb3_vpcpm.report.build_report`) puts them
next to a run's table and curves. Returns are episode returns, mean ± std over 5 seeds, 10 evaluation episodes
every 10k environment steps (action repeat counted).

- **Table 2** of the paper (VPCPM), at 100k and 500k environment steps: RAD and DrQ from scratch, and with the
  VPCPM-pretrained encoder.
- **State SAC**: SAC on the true state at 100k environment steps, from the CURL paper (Laskin et al., 2020,
  Table 1), which reports no std. An upper reference for what a perfect representation could give.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Reference:
    """One published configuration: its label, where it comes from, the algorithm it is compared with and its
    returns by environment steps and task (``std`` None where the source gives none)."""

    label: str
    source: str
    #: the runs' algorithm this reference is shown for (None: every algorithm)
    algo: str | None
    returns: dict[int, dict[str, tuple[float, float | None]]]

    def at(self, task: str, env_steps: int) -> tuple[float, float | None] | None:
        """``(mean, std)`` at exactly ``env_steps`` for ``task``, or None if the source has no such entry."""
        return self.returns.get(env_steps, {}).get(task)


def _value(cell: str) -> tuple[float, float | None]:
    """``"454±155"`` -> ``(454.0, 155.0)``; ``"835"`` -> ``(835.0, None)``."""
    mean, _, std = cell.partition("±")
    return float(mean), float(std) if std else None


def _columns(text: str) -> list[dict[str, tuple[float, float | None]]]:
    """A table written as the paper prints it (``task value value ...`` lines) -> one ``{task: value}`` per column."""
    rows = [line.split() for line in text.strip().splitlines()]
    return [{row[0]: _value(row[1 + column]) for row in rows} for column in range(len(rows[0]) - 1)]


# Table 2 of the paper: per task, RAD, RAD+VPCPM, DrQ, DrQ+VPCPM.
_TABLE2_TEXT = {
    100_000: """
        finger-spin        860±29   974±15   901±104  958±20
        cartpole-swingup   454±155  798±42   759±92   825±40
        reacher-easy       704±212  855±117  601±213  720±65
        cheetah-run        365±31   420±81   344±67   384±45
        walker-walk        493±175  614±128  612±164  651±115
        ball_in_cup-catch  421±247  918±25   913±53   959±7
    """,
    500_000: """
        finger-spin        982±2    985±15   938±103  988±5
        cartpole-swingup   867±10   870±13   868±10   877±11
        reacher-easy       945±34   965±41   942±71   945±43
        cheetah-run        573±35   670±7    660±96   698±47
        walker-walk        948±11   952±15   921±45   960±10
        ball_in_cup-catch  962±5    964±13   963±9    968±4
    """,
}
_TABLE2 = {steps: _columns(text) for steps, text in _TABLE2_TEXT.items()}


def _paper_table2(column: int) -> dict[int, dict[str, tuple[float, float | None]]]:
    return {steps: columns[column] for steps, columns in _TABLE2.items()}


_STATE_SAC = """
    finger-spin        811
    cartpole-swingup   835
    reacher-easy       746
    cheetah-run        616
    walker-walk        891
    ball_in_cup-catch  746
"""

#: Every published reference, in the order a report shows them.
REFERENCES: tuple[Reference, ...] = (
    Reference("paper RAD", "VPCPM paper, Table 2, 5 seeds", "rad", _paper_table2(0)),
    Reference("paper RAD+VPCPM", "VPCPM paper, Table 2, 5 seeds", "rad", _paper_table2(1)),
    Reference("paper DrQ", "VPCPM paper, Table 2, 5 seeds", "drq", _paper_table2(2)),
    Reference("paper DrQ+VPCPM", "VPCPM paper, Table 2, 5 seeds", "drq", _paper_table2(3)),
    Reference("state SAC", "CURL paper, Table 1: SAC on the true state", None, {100_000: _columns(_STATE_SAC)[0]}),
)


def references_for(algos: set[str], tasks: set[str], env_steps: list[int]) -> list[Reference]:
    """The references worth a column for runs of ``algos`` on ``tasks`` tabled at ``env_steps``: those of the
    runs' algorithms (and the algorithm-free ones) with an entry for at least one of the tasks and steps."""
    return [ref for ref in REFERENCES
            if (ref.algo is None or ref.algo in algos)
            and any(ref.at(task, step) is not None for task in tasks for step in env_steps)]
