"""Published returns to compare runs with: the paper's Table 2 and the state-based SAC reference.

The one place the code takes these numbers from: ``sb3-vpcpm report`` (:func:`sb3_vpcpm.report.build_report`)
puts them next to a run's table and curves, and an agent's model card next to its evaluation
(:mod:`sb3_vpcpm.cards`). All are episode returns.

- **Table 2** of the paper (VPCPM), at 100k and 500k environment steps, mean ± std over 5 seeds (10 evaluation
  episodes every 10k environment steps, action repeat counted): RAD and DrQ from scratch (the encoder learnt end
  to end), and with the VPCPM-pretrained encoder, which the paper fine-tunes (its section 5.2).
- **State SAC**: SAC on the true state at 100k environment steps, from the CURL paper (Laskin et al., 2020,
  Table 1), quoted by its mean. An upper reference for what a perfect representation could give.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Reference:
    """One published configuration: its label, where it comes from, the algorithm it is compared with, its
    returns by environment steps and task (``std`` None where it is quoted without one) and how plots draw it."""

    label: str
    source: str
    #: the runs' algorithm this reference is shown for (None: every algorithm)
    algo: str | None
    returns: dict[int, dict[str, tuple[float, float | None]]]
    #: matplotlib marker and colour, the same in every plot
    marker: str = "o"
    color: str = "0.35"

    def at(self, task: str, env_steps: int) -> tuple[float, float | None] | None:
        """``(mean, std)`` at exactly ``env_steps`` for ``task``, or None if the source has no such entry."""
        return self.returns.get(env_steps, {}).get(task)

    def text(self, task: str, env_steps: int) -> str | None:
        """``"454 ± 155"`` (``"835"`` without a std) at ``env_steps`` for ``task``, or None without an entry."""
        value = self.at(task, env_steps)
        if value is None:
            return None
        mean, std = value
        return f"{mean:.0f}" if std is None else f"{mean:.0f} ± {std:.0f}"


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
    """One column of Table 2 (0: RAD, 1: RAD+VPCPM, 2: DrQ, 3: DrQ+VPCPM), by environment steps and task."""
    return {steps: columns[column] for steps, columns in _TABLE2.items()}


_STATE_SAC = """
    finger-spin        811
    cartpole-swingup   835
    reacher-easy       746
    cheetah-run        616
    walker-walk        891
    ball_in_cup-catch  746
"""

_SCRATCH = "VPCPM paper, Table 2, 5 seeds: encoder learnt end to end"
_PRETRAINED = "VPCPM paper, Table 2, 5 seeds: VPCPM encoder, fine-tuned"

#: Every published reference, in the order a report shows them.
REFERENCES: tuple[Reference, ...] = (
    Reference("Table 2 RAD", _SCRATCH, "rad", _paper_table2(0), marker="v", color="tab:gray"),
    Reference("Table 2 RAD+VPCPM", _PRETRAINED, "rad", _paper_table2(1), marker="^", color="black"),
    Reference("Table 2 DrQ", _SCRATCH, "drq", _paper_table2(2), marker="<", color="tab:gray"),
    Reference("Table 2 DrQ+VPCPM", _PRETRAINED, "drq", _paper_table2(3), marker=">", color="black"),
    Reference("state SAC", "CURL paper, Table 1: SAC on the true state, mean", None,
              {100_000: _columns(_STATE_SAC)[0]}, marker="*", color="tab:olive"),
)

#: The algorithms some reference is published for.
ALGOS = frozenset(ref.algo for ref in REFERENCES if ref.algo is not None)


def references_for(algos: set[str], tasks: set[str], env_steps: list[int]) -> list[Reference]:
    """The references worth showing next to runs of ``algos`` on ``tasks`` at ``env_steps``: those of the runs'
    algorithms (and the algorithm-free ones) with an entry for at least one of the tasks and steps."""
    return [ref for ref in REFERENCES
            if (ref.algo is None or ref.algo in algos)
            and any(ref.at(task, step) is not None for task in tasks for step in env_steps)]
