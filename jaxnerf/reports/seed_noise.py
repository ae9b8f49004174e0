"""Differences between settings measured over seeds, and whether they exceed the noise.

A setting's figure is the mean over its seeds; the seed-to-seed spread (sample standard
deviation) says how far another draw of the same setting would land. The difference
of two settings' means has the standard error sqrt(s_a^2 / n_a + s_b^2 / n_b). A
setting run with one seed has no spread of its own: it borrows the other setting's
(the runs of one scene and one preset vary alike from seed to seed), and the result
says so. A difference counts as an ordering only beyond RESOLVED_SIGMAS standard
errors; within that it is reported as seed noise, not as a finding.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Sequence

# A difference is resolved beyond this many standard errors (about 95% two-sided).
RESOLVED_SIGMAS = 2.0


@dataclasses.dataclass(frozen=True)
class Spread:
    """Mean and sample std over the seeds of one setting (std None for one seed)."""

    mean: float
    std: float | None
    count: int


def spread(values: Sequence[float]) -> Spread | None:
    """The Spread of the values (None: none)."""
    values = [float(v) for v in values]
    if not values:
        return None
    std = statistics.stdev(values) if len(values) > 1 else None
    return Spread(statistics.fmean(values), std, len(values))


@dataclasses.dataclass(frozen=True)
class Difference:
    """A setting's mean minus the reference's, with its standard error.

    sigma: None when neither side has more than one seed.
    borrowed: which side's spread stood in for the other's one-seed side ('' none,
      'reference': the reference's std used for the setting, 'setting': the reverse).
    """

    value: float
    sigma: float | None
    borrowed: str

    @property
    def resolved(self) -> bool:
        return self.sigma is not None and abs(self.value) > RESOLVED_SIGMAS * self.sigma

    def verdict(self, paper: float | None = None) -> str:
        """'within seed noise', 'higher'/'lower', and beside the paper's difference
        whether the signs agree ('no seed spread' without a sigma)."""
        if self.sigma is None:
            return "no seed spread (one seed each): no ordering"
        if not self.resolved:
            return f"within seed noise (|d| <= {RESOLVED_SIGMAS:g} sigma)"
        way = "higher" if self.value > 0 else "lower"
        if paper is None or paper == 0:
            return way
        agrees = (self.value > 0) == (paper > 0)
        return f"{way}: {'same sign as' if agrees else 'opposite to'} the paper"


def difference(setting: Spread, reference: Spread) -> Difference:
    """setting.mean - reference.mean and its standard error (module docstring)."""
    value = setting.mean - reference.mean
    s_std, r_std, borrowed = setting.std, reference.std, ""
    if s_std is None and r_std is not None:
        s_std, borrowed = r_std, "reference"
    elif r_std is None and s_std is not None:
        r_std, borrowed = s_std, "setting"
    if s_std is None or r_std is None:
        return Difference(value, None, "")
    sigma = math.sqrt(s_std**2 / setting.count + r_std**2 / reference.count)
    return Difference(value, sigma, borrowed)


def format_difference(d: Difference | None, digits: int) -> str:
    """'+1.23 ± 0.45' (± one standard error; '*' where the std was borrowed), '-' for
    none."""
    if d is None:
        return "-"
    if d.sigma is None:
        return f"{d.value:+.{digits}f}"
    mark = "*" if d.borrowed else ""
    return f"{d.value:+.{digits}f} ± {d.sigma:.{digits}f}{mark}"


def format_spread(s: Spread | None, digits: int) -> str:
    """'31.01 ± 0.12' (mean ± std over seeds), the mean alone for one seed, '-' none."""
    if s is None:
        return "-"
    if s.std is None:
        return f"{s.mean:.{digits}f}"
    return f"{s.mean:.{digits}f} ± {s.std:.{digits}f}"
