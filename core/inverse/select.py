"""Model selection: which material model and texture the data support.

The Bayesian information criterion with the noise scale unknown (Schwarz 1978):
BIC = n ln(RSS / n) + k ln n over n = 3 N residuals, k free parameters. The scale is
estimated rather than taken from the noise variances so that model error (registration,
interreflection) does not make every extra parameter look significant; the RSS is the
robust-weighted one of each candidate's own fit.
"""

from __future__ import annotations

import math

MODEL_PARAMETERS = {"lambert": 0, "lambert+beckmann": 5}
"""Shared parameters beyond the albedos: ks (3), roughness, ior."""


def bic(rss: float, n_residuals: int, n_parameters: int) -> float:
    """BIC of a least-squares fit with unknown noise scale."""
    n = max(n_residuals, 1)
    return n * math.log(max(rss, 1e-300) / n) + n_parameters * math.log(n)


def choose(candidates: dict[str, tuple[float, int]], n_residuals: int) -> tuple[str, dict[str, float]]:
    """The candidate with the smallest BIC, and every candidate's BIC.

    candidates: name -> (rss, parameter count).
    """
    scores = {k: bic(rss, n_residuals, p) for k, (rss, p) in candidates.items()}
    return min(scores, key=scores.get), scores
