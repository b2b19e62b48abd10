"""Typed results: they print as tables and convert to the stable JSON layout.

JSON layout (``MetricsResult.to_dict()``; format ``recapa-jax.metrics/1``)::

    {
      "action":  LEVEL,
      "subgoal": LEVEL
    }

    LEVEL = {
      "epr":          {"1": EST, "2": EST, ...},   # EPR_k, keyed by k as a string
      "pac_ratio":    {"1": EST, ...},             # PAC_k = q(k) / q(1)
      "auc_epr":      {"3": EST, "5": EST},        # keyed by W: sum_{k<=W} EPR_k
      "auc_pac":      {"3": EST, "5": EST},        # mean_{k<=W} PAC_k
      "pac_slope":    EST,                         # -slope of ln q(D) on D
      "epr_slope":    EST,                         # slope of EPR_k on k
      "case_rate":    {"1": EST, ...},             # q(k) = P(e_{t0+k}=1 | e_{t0}=1)
      "control_rate": {"1": EST, ...},             # P(e_{t~+k}=1 | e_{t~}=0, no prior error)
      "n_episodes": int, "n_cases": int,
      "settings":   {...estimator settings used...},
      "censoring":  {"quantile", "remaining_horizon_quantile", "max_safe_lag", "flagged"},
      "diagnostics": {"ipcw_coverage": {"k": x}, "n_controls": {"k": x}, ...},
      "notes": [str, ...],       # PAC support, regularisation, positivity, censoring
      "format": "recapa-jax.metrics/1", "level": "action"
    }

    EST = {"value": x, "ci": [lo, hi], "n": count}      # plus "reason": str when undefined

Undefined numbers are ``null`` (NaN in Python) and come with a ``"reason"``: no
case, censoring, no matching control, or too little support for PAC (fewer than
``pac_min_cases`` first-error cases observed at lag 1, or fewer than
``pac_min_errors`` errors at ``t0 + 1``; see :func:`recapa_jax.metrics.pac_support`).
``n`` is the number of cases behind the number (observed at lag ``k`` for
per-lag values; all cases for summaries).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

from ...files import write_text
from ..estimators.indicators import CensoringReport

__all__ = ["FORMAT", "Estimate", "LevelResult", "MetricsResult"]

FORMAT = "recapa-jax.metrics/1"


def _num(x) -> float | None:
    x = float(x)
    return None if not math.isfinite(x) else x


def _fmt(x: float, width: int = 7) -> str:
    return f"{x:{width}.3f}" if math.isfinite(x) else f"{'nan':>{width}}"


@dataclass(frozen=True)
class Estimate:
    """A number ``value`` (NaN = undefined) with its percentile bootstrap interval ``ci =
    (lo, hi)`` (NaN if unavailable), the ``n`` cases behind it, and ``reason``: why the
    value (or the CI) is undefined, else None."""

    value: float
    ci: tuple[float, float]
    n: int
    reason: str | None = None

    @property
    def defined(self) -> bool:
        return math.isfinite(self.value)

    def to_dict(self) -> dict:
        d = {
            "value": _num(self.value),
            "ci": [_num(self.ci[0]), _num(self.ci[1])],
            "n": int(self.n),
        }
        if self.reason:
            d["reason"] = self.reason
        return d

    def __str__(self) -> str:
        if not self.defined:
            return "undefined"
        if math.isfinite(self.ci[0]):
            return f"{self.value:.3f} [{self.ci[0]:.3f}, {self.ci[1]:.3f}]"
        return f"{self.value:.3f} [ci n/a]"


def _keyed(d: dict | Estimate) -> dict:
    """An :class:`Estimate`, or ``{k: Estimate}`` keyed by ``str(k)``, as JSON."""
    return d.to_dict() if isinstance(d, Estimate) else {str(k): v.to_dict() for k, v in d.items()}


@dataclass
class LevelResult:
    """EPR / PAC of one error level (``"action"`` or ``"subgoal"``): the fields of the
    module's JSON layout (``{k: Estimate}`` per lag, ``{W: Estimate}`` per window), plus
    ``replicates``: name -> ``[R, ...]`` bootstrap replicates (for comparisons; not in the
    JSON), per-lag arrays with one column per requested lag that some episode is long
    enough to show, NaN in the columns of undefined numbers.
    """

    level: str
    n_episodes: int
    n_cases: int
    epr: dict
    pac_ratio: dict
    case_rate: dict
    control_rate: dict
    auc_epr: dict
    auc_pac: dict
    pac_slope: Estimate
    epr_slope: Estimate
    settings: dict
    censoring: CensoringReport
    diagnostics: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    replicates: dict = field(default_factory=dict, repr=False)

    @property
    def lags(self) -> list[int]:
        return sorted(self.epr)

    def to_dict(self) -> dict:
        numbers = ("epr", "pac_ratio", "auc_epr", "auc_pac", "pac_slope", "epr_slope")
        numbers += ("case_rate", "control_rate")
        return {
            "format": FORMAT,
            "level": self.level,
            "n_episodes": int(self.n_episodes),
            "n_cases": int(self.n_cases),
            **{name: _keyed(getattr(self, name)) for name in numbers},
            "settings": self.settings,
            "censoring": self.censoring.to_dict(),
            "diagnostics": {
                name: {str(k): _num(v) for k, v in vals.items()}
                for name, vals in self.diagnostics.items()
            },
            "notes": list(self.notes),
        }

    def __str__(self) -> str:
        s = self.settings
        conf = int(round(100 * s.get("confidence", 0.95)))
        matched = s.get("estimator") == "matched"
        match = f" match_on={','.join(s.get('match_on') or []) or 'none'}" if matched else ""
        lines = [
            f"level '{self.level}': {self.n_episodes} episodes, {self.n_cases} cases | "
            f"estimator={s.get('estimator')}{match} ipcw={'on' if s.get('ipcw') else 'off'} | "
            f"{s.get('n_resamples')} resamples, {conf}% CI",
            f"{'k':>4}  {'EPR_k':>7} {'CI':>17}  {'n':>7}  {'q(k)':>7} {'p_ctrl':>7}  "
            f"{'PAC_k':>7} {'CI':>17}",
        ]
        for k in self.lags:
            e, p = self.epr[k], self.pac_ratio[k]
            flag = "  *censoring" if k in self.censoring.flagged else ""
            lines.append(
                f"{k:>4}  {_fmt(e.value)} [{_fmt(e.ci[0])},{_fmt(e.ci[1])}]  {e.n:>7}  "
                f"{_fmt(self.case_rate[k].value)} {_fmt(self.control_rate[k].value)}  "
                f"{_fmt(p.value)} [{_fmt(p.ci[0])},{_fmt(p.ci[1])}]{flag}"
            )
        for w in sorted(self.auc_epr):
            lines.append(
                f"  AUC-EPR_{w:<3} {self.auc_epr[w]!s:<28} AUC-PAC_{w:<3} {self.auc_pac[w]!s}"
            )
        lo, hi = s.get("pac_range", (None, None))
        lines.append(f"  PAC (-slope ln q, D={lo}..{hi}) {self.pac_slope}")
        lines.append(f"  EPR slope over k        {self.epr_slope}")
        named = [(f"EPR_{k}", e) for k, e in self.epr.items()]
        named += [(f"PAC_{k}", e) for k, e in self.pac_ratio.items()]
        named += [("PAC slope", self.pac_slope), ("EPR slope", self.epr_slope)]
        named += [(f"AUC-EPR_{w}", e) for w, e in self.auc_epr.items()]
        named += [(f"AUC-PAC_{w}", e) for w, e in self.auc_pac.items()]
        reasons = [f"{name}: {e.reason}" for name, e in named if e.reason]
        if reasons:
            lines.append("  undefined:")
            lines.extend(f"    - {r}" for r in dict.fromkeys(reasons))
        if self.notes:
            lines.append("  notes:")
            lines.extend(f"    - {n}" for n in self.notes)
        return "\n".join(lines)


@dataclass
class MetricsResult:
    """EPR / PAC for one model, one :class:`LevelResult` per level.

    ``result["action"]`` gives a level; ``to_dict()`` gives the JSON layout of
    this module's docstring; ``str(result)`` a table.
    """

    levels: dict
    label: str = "model"

    def __getitem__(self, level: str) -> LevelResult:
        try:
            return self.levels[level]
        except KeyError:
            raise KeyError(f"no level '{level}' in this result; have {list(self.levels)}") from None

    def to_dict(self) -> dict:
        return {name: lvl.to_dict() for name, lvl in self.levels.items()}

    def to_json(self, path=None, **kwargs) -> str:
        """Serialise :meth:`to_dict` (NaN as null); write it to ``path`` if given (atomically)."""
        text = json.dumps(self.to_dict(), indent=kwargs.pop("indent", 2), allow_nan=False, **kwargs)
        if path is not None:
            write_text(path, text + "\n")
        return text

    def __str__(self) -> str:
        return "\n\n".join([f"== {self.label} ==", *map(str, self.levels.values())])
