"""Real data: the f1tenth velocity steps of ``shared/data/f1tenth-steps`` (when present).

Measured on these 25 runs (fit % is MATLAB's NRMSE fit of the model AICc chooses): the 13 runs
with a velocity step fit at 78-96 %, median 95 %; the lowest is run 12, whose speed jumps to
0.12 m/s in the first sample and falls back before rising, which no linear model here has. The
bound below, 75 %, sits under that worst run with a margin for solver differences; the median
bound, 90 %, says the typical run is a good fit and not only the worst one acceptable. The
other 12 runs hold a constant command while steering (no step to fit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sysid.identify import identify
from sysid.tables import read_shared_layout

MIN_FIT_PCT = 75.0
MIN_MEDIAN_FIT_PCT = 90.0


def test_every_usable_f1tenth_run_fits_above_the_bound(f1tenth_runs: list[Path]) -> None:
    fits_pct = []
    for run in f1tenth_runs:
        log = read_shared_layout(run)
        if np.ptp(log.command.value) == 0:
            continue  # constant command: no step in this run
        ident = identify([log])
        (fit,) = ident.fits
        assert fit.chosen is not None
        chosen = fit.models[fit.chosen]
        assert chosen.fit_pct >= MIN_FIT_PCT, f"{run.name}: fit {chosen.fit_pct:.1f} %"
        assert 0.02 < fit.models["first_order"].tau_s < 1.0, run.name
        assert 0.0 <= fit.models["fopdt"].dead_time_s <= 0.3, run.name
        fits_pct.append(chosen.fit_pct)
    assert len(fits_pct) >= 10
    assert float(np.median(fits_pct)) >= MIN_MEDIAN_FIT_PCT
