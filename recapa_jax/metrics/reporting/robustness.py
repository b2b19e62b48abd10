"""The matched estimator under several matching choices (Appendix E: "verify
results are stable to the choice of phi and distance metric")."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..arrays import metrics_from_arrays
from ..estimators.epr import CONTEXT_KEYS
from ..options import MetricsOptions
from .estimates import LevelResult, _fmt, _num

__all__ = ["RobustnessReport", "matching_robustness"]


@dataclass
class RobustnessReport:
    """``results[name]``: a :class:`LevelResult` per matching choice; ``spread[number]``:
    the max - min over choices; ``stable[number]``: every choice lies inside the
    reference choice's CI."""

    reference: str
    results: dict
    spread: dict
    stable: dict

    def to_dict(self) -> dict:
        def pick(r: LevelResult):
            d = {name: e.to_dict() for name, e in _named(r).items()}
            keys = ("match_on", "exclude_own_episode", "metric")
            d["settings"] = {k: r.settings[k] for k in keys}
            return d

        return {
            "reference": self.reference,
            "choices": {name: pick(r) for name, r in self.results.items()},
            "spread": {k: _num(v) for k, v in self.spread.items()},
            "stable": dict(self.stable),
        }

    def __str__(self) -> str:
        names = list(self.spread)

        def row(label, cells):
            return f"  {label:<34}" + "".join(f" {c:>9}" for c in cells)

        out = [f"matching robustness (reference: {self.reference})", row("choice", names)]
        for name, r in self.results.items():
            ests = _named(r)
            out.append(row(name, [_fmt(ests[n].value, 9) for n in names]))
        out.append(row("spread (max - min)", [_fmt(self.spread[n], 9) for n in names]))
        out.append(row("inside reference CI", ["yes" if self.stable[n] else "NO" for n in names]))
        return "\n".join(out)


def _named(r: LevelResult) -> dict:
    """The numbers compared across choices: ``EPR_k`` and ``AUC-EPR_W`` by name."""
    named = {f"EPR_{k}": e for k, e in r.epr.items()}
    named.update({f"AUC-EPR_{w}": e for w, e in r.auc_epr.items()})
    return named


def _choice_name(match_on, exclude_own, metric) -> str:
    name = "+".join(match_on) if match_on else "none (all controls)"
    if exclude_own:
        name += " [other episodes]"
    if "latent" in match_on:
        name += f" [{metric}]"
    return name


def _default_choices(given: tuple, with_latent: bool) -> list[dict]:
    choices = [{"match_on": ()}] + [{"match_on": (k,)} for k in given]
    if len(given) > 1:
        choices.append({"match_on": given})
    choices += [{"match_on": given + ("time",)}, {"match_on": given, "exclude_own_episode": True}]
    if with_latent:
        choices += [{"match_on": given + ("latent",), "metric": m} for m in ("euclidean", "cosine")]
    return choices


def _choice(choice: Mapping) -> tuple[tuple, bool, str]:
    """``(match_on, exclude_own_episode, metric)`` of a matching choice."""
    ch = dict(choice)
    out = (
        tuple(ch.pop("match_on", ())),
        bool(ch.pop("exclude_own_episode", False)),
        ch.pop("metric", "euclidean"),
    )
    if ch:
        raise ValueError(f"unknown keys in a matching choice: {sorted(ch)}")
    return out


def matching_robustness(
    errors,
    lengths=None,
    *,
    subgoal=None,
    horizon=None,
    category=None,
    latent=None,
    choices: Sequence[Mapping] | None = None,
    level: str = "action",
    options: MetricsOptions | None = None,
    **kwargs,
) -> RobustnessReport:
    """Run the matched estimator under several matching choices.

    Args:
      errors: ``[E, T]`` 0/1 errors; lengths: ``[E]``; context as in
        :func:`metrics_from_arrays`.
      choices: list of dicts with ``match_on`` (and optionally
        ``exclude_own_episode``, ``metric``); the first is the reference. Default: no
        matching, each key alone, all keys (the reference), all keys + time, all keys
        from other episodes only, and all keys + latent (euclidean and cosine) when
        latent is given.
      options: estimation settings (``estimator``, ``match_on``,
        ``exclude_own_episode`` and ``metric`` are set by each choice), overridden by
        the :class:`MetricsOptions` fields in ``**kwargs``.
    """
    ctx = {"subgoal": subgoal, "horizon": horizon, "category": category}
    given = tuple(k for k in CONTEXT_KEYS if ctx[k] is not None)
    base = MetricsOptions.from_kwargs(options, **kwargs)
    if choices is None:  # the reference: all keys, else the first choice
        ref_name = _choice_name(given, False, "euclidean")
        choices = _default_choices(given, latent is not None)
    else:
        ref_name = _choice_name(*_choice(choices[0]))
    results = {}
    for ch in choices:
        mo, excl, metric = _choice(ch)
        name = _choice_name(mo, excl, metric)
        opts = base.replace(
            estimator="matched", match_on=mo, exclude_own_episode=excl, metric=metric
        )
        res = metrics_from_arrays(
            {level: errors},
            lengths,
            latent=latent if "latent" in mo else None,
            **{k: v for k, v in ctx.items() if v is not None},
            options=opts,
        )
        results[name] = res[level]
    named = {name: _named(r) for name, r in results.items()}
    spread, stable = {}, {}
    for key, ref_estimate in named[ref_name].items():
        vals = np.array([named[n][key].value for n in named], dtype=np.float64)
        fin = vals[np.isfinite(vals)]
        spread[key] = float(fin.max() - fin.min()) if fin.size else math.nan
        lo, hi = ref_estimate.ci
        stable[key] = bool(fin.size and math.isfinite(lo) and np.all((fin >= lo) & (fin <= hi)))
    return RobustnessReport(reference=ref_name, results=results, spread=spread, stable=stable)
