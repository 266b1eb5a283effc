"""Tables 3-6 from per-run summaries: the statistics, and seeds without a value."""

import numpy as np
from scipy import stats

from terralearn.reports.report import markdown_tables, tables_from_runs


def _run(controller, seed, **values):
    return {"controller": controller, "seed": seed, "completed": True, **values}


def test_a_seed_that_never_converged_is_counted_not_averaged_away():
    # three learner seeds: one never converged (None, as reproduce stores a NaN time)
    times = [60.0, None, 64.0, 62.5]
    runs = [_run("ga", s, J_tot=10.0 + s, T_c_control=t) for s, t in enumerate(times)]
    runs += [_run("baseline", s, J_tot=150.0 + s) for s in range(4)]
    tables = tables_from_runs(runs)
    stat = tables["table6"]["rows"]["T_c_control"]["ga"]["measured"]
    finite = np.array([60.0, 64.0, 62.5])
    low, high = stats.t.interval(0.95, finite.size - 1, finite.mean(), stats.sem(finite))
    assert (stat["n"], stat["of"]) == (3, 4)
    np.testing.assert_allclose(
        [stat["mean"], stat["low"], stat["high"]], [62.1667, low, high], rtol=1e-4
    )
    text = "\n".join(markdown_tables(tables))
    row = next(line for line in text.splitlines() if line.startswith("| T_c_control"))
    assert "(3 of 4 seeds; 1 never converged)" in row
    # where every seed has a value, nothing is added
    j_row = next(line for line in text.splitlines() if line.startswith("| J_tot "))
    assert "seeds" not in j_row
