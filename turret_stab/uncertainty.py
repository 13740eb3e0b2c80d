"""Parameter uncertainty for Monte Carlo studies: scenario keys drawn per replicate.

A Monte Carlo study's ``[uncertain]`` table maps dotted scenario keys to distributions::

    [uncertain."friction.coulomb"]        # Coulomb level +-20% around the base scenario's
    distribution = "uniform"
    low = 0.8
    high = 1.2
    relative = true                       # the draw multiplies the variant's own value

``uniform`` takes ``low`` < ``high``; ``normal`` takes ``mean`` and ``std`` > 0; ``lognormal`` takes
``median`` > 0 and ``sigma`` > 0 (the log of the value is normal with mean ln(median) and std
sigma). Each key has its own generator, seeded from the replicate's seed and the key's name, so the
draws of one key do not change when another key is added, and replicate ``s`` draws the same values
in every variant: comparisons between variants are paired in the parameters as in the noise.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import short_repr
from .params import KeyDoc, is_finite_number, is_number

DISTRIBUTIONS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "lognormal": ("median", "sigma")}
"""Each distribution's two parameters, in the order :class:`Uncertain` keeps them."""
UNCERTAIN_KEY_DOCS = {
    "distribution": KeyDoc("string", "required", "the distribution drawn from", allowed=", ".join(DISTRIBUTIONS)),
    "low": KeyDoc("number", "required", "uniform: lower end", allowed="finite"),
    "high": KeyDoc("number", "required", "uniform: upper end", allowed="above low"),
    "mean": KeyDoc("number", "required", "normal: mean", allowed="finite"),
    "std": KeyDoc("number", "required", "normal: standard deviation", allowed="> 0"),
    "median": KeyDoc("number", "required", "lognormal: median (the log is normal about ln(median))", allowed="> 0"),
    "sigma": KeyDoc("number", "required", "lognormal: standard deviation of the log", allowed="> 0"),
    "relative": KeyDoc("boolean", "false", "the draw multiplies the variant's own value of the key"),
}
"""The keys of an ``[uncertain."KEY"]`` table: ``distribution``, its two parameters, ``relative``."""


@dataclass(frozen=True)
class Uncertain:
    """One uncertain scenario key: ``distribution`` with parameters ``a``, ``b`` (see DISTRIBUTIONS)."""

    key: str
    distribution: str
    a: float
    b: float
    relative: bool = False

    def draw(self, seed: int) -> float:
        """The value (or the factor, if ``relative``) of replicate ``seed``."""
        rng = np.random.default_rng([seed, zlib.crc32(self.key.encode())])
        if self.distribution == "uniform":
            return float(rng.uniform(self.a, self.b))
        if self.distribution == "normal":
            return float(rng.normal(self.a, self.b))
        return float(rng.lognormal(math.log(self.a), self.b))

    def value(self, seed: int, doc: dict[str, Any]) -> float:
        """The key's value in replicate ``seed`` of the variant whose scenario document is ``doc``."""
        x = self.draw(seed)
        return x * lookup(doc, self.key) if self.relative else x


def lookup(doc: dict[str, Any], dotted: str) -> Any:
    """The value at ``dotted`` in a scenario document (``observer.obs2.k1`` names a list entry), or None
    if it is not set there."""
    node: Any = doc
    for part in dotted.split("."):
        if isinstance(node, list):  # a list of named tables: the entry of that name
            node = next((x for x in node if isinstance(x, dict) and x.get("name") == part), None)
        elif isinstance(node, dict):
            node = node.get(part)
        else:
            return None
        if node is None:
            return None
    return node


def parse_uncertain(table: Any, where: str) -> tuple[list[Uncertain], list[str]]:
    """(the uncertain keys of an ``[uncertain]`` table, problems as ``where.key.field: ...`` lines)."""
    if not isinstance(table, dict):
        return [], [f"{where}: expected a table of dotted keys, each a table with a distribution"]
    out, problems = [], []
    for key, spec in table.items():
        at = f"{where}.{key}"
        if not isinstance(spec, dict):
            problems.append(f"{at}: expected a table with distribution and its parameters (got {short_repr(spec)})")
            continue
        dist = spec.get("distribution")
        if dist not in DISTRIBUTIONS:
            problems.append(
                f"{at}.distribution: unknown (got {short_repr(dist)}, expected one of {', '.join(DISTRIBUTIONS)})"
            )
            continue
        names = DISTRIBUTIONS[dist]
        unknown = [k for k in spec if k not in ("distribution", "relative", *names)]
        problems += [f"{at}.{k}: unknown key (expected distribution, {', '.join(names)}, relative)" for k in unknown]
        values = []
        for name in names:
            v = spec.get(name)
            if not is_finite_number(v):
                problems.append(f"{at}.{name}: missing or not a finite number (got {short_repr(v)})")
            values.append(float(v) if is_number(v) else math.nan)
        a, b = values
        if dist == "uniform" and math.isfinite(a) and math.isfinite(b) and not a < b:
            problems.append(f"{at}.high: not above low (got low {a:g}, high {b:g})")
        elif dist == "uniform" and math.isfinite(a) and math.isfinite(b) and not math.isfinite(b - a):
            problems.append(f"{at}: high - low overflows (got low {a:g}, high {b:g}, expected a finite width)")
        if dist == "normal" and math.isfinite(b) and not b > 0:
            problems.append(f"{at}.std: out of range (got {b:g}, expected > 0)")
        if dist == "lognormal":
            problems += [
                f"{at}.{n}: out of range (got {x:g}, expected > 0)"
                for n, x in zip(names, values, strict=True)
                if math.isfinite(x) and not x > 0
            ]
        relative = spec.get("relative", False)
        if not isinstance(relative, bool):
            problems.append(f"{at}.relative: wrong type (got {short_repr(relative)}, expected true or false)")
        out.append(Uncertain(key, dist, a, b, relative is True))
    return out, problems
