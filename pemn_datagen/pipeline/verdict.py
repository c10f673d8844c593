"""The verdict of ``rule-check``: the shares of goals and collisions that the rule driver
must reach on every level, and the PASS/FAIL line of one level. Imports nothing heavy, so
that the command line can show the thresholds' defaults."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..sim.codes import OUTCOMES

if TYPE_CHECKING:
    from .checks import RuleCheck


@dataclass(frozen=True)
class RuleThresholds:
    """What ``rule-check`` asks of the rule driver on every level (shares in [0, 1]). The
    defaults hold on every level of ``specs/level1-6.yaml`` with its 500 held-out maps."""

    min_lone_goal: float = 0.99
    """Share of lone cars that reach their goal, at least."""
    min_both_goal: float = 0.95
    """Share of two-car episodes in which both cars reach their goal, at least."""
    max_collision: float = 0.01
    """Share of the cars of two-car episodes that collide, at most."""


def verdict(check: RuleCheck, limits: RuleThresholds) -> tuple[bool, str]:
    """Whether ``check`` meets ``limits``, and its one-line verdict: ``level 3: PASS (...)``
    with the three figures, or ``level 3: FAIL: ...`` naming each figure out of bounds and
    what the two-car episodes ended in instead of the goal."""
    lone, pair = check.lone.rate("goal"), check.pair.episode_success
    coll = check.pair.rate("collision")
    figures = [
        ("lone goal", lone, ">=", limits.min_lone_goal, lone >= limits.min_lone_goal),
        ("both goal", pair, ">=", limits.min_both_goal, pair >= limits.min_both_goal),
        ("collision", coll, "<=", limits.max_collision, coll <= limits.max_collision),
    ]
    if all(ok for *_, ok in figures):
        said = ", ".join(f"{name} {v:.3f} {op} {lim:.3f}" for name, v, op, lim, _ in figures)
        return True, f"level {check.level}: PASS ({said})"
    below = {">=": "<", "<=": ">"}
    said = ", ".join(
        f"{name} {v:.3f} {below[op]} {lim:.3f}" for name, v, op, lim, ok in figures if not ok
    )
    ends = [f"{o} {check.pair.rate(o):.3f}" for o in OUTCOMES if o != "goal" and check.pair.rate(o)]
    instead = f" (cars of two-car episodes: {', '.join(ends)})" if ends else ""
    return False, f"level {check.level}: FAIL: {said}{instead}"
