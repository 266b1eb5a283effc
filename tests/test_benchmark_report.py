"""``python -m benchmarks``'s report from stored results (``benchmarks/RESULTS.json``): the
throughput section gives complete experiments as the rate and the per-period rows' rate over
2,423 periods as an upper bound only."""

import copy
import json
from pathlib import Path

from benchmarks.__main__ import _report

RESULTS = json.loads((Path(__file__).parents[1] / "benchmarks" / "RESULTS.json").read_text())
WALLS = {"latency": 1.0, "memory": 1.0, "throughput": 1.0, "identification": 1.0, "total": 4.0}


def _throughput_section(results) -> list[str]:
    lines = _report(results, WALLS, [], "test machine")
    start = lines.index("## 2. Batch throughput (all cores)")
    end = lines.index("## 3. Identification against established libraries")
    return lines[start:end]


def test_the_rate_is_that_of_complete_experiments():
    section = _throughput_section(RESULTS)
    rows = [line for line in section if line.startswith("| ") and "configuration" not in line]
    complete = [r for r in RESULTS["throughput"] if r.get("complete")]
    assert complete and len(rows) == len(RESULTS["throughput"])
    for row, result in zip(rows, RESULTS["throughput"], strict=True):
        if result.get("complete"):
            # rovers over the wall time, and the periods each experiment drove
            assert f"**{result['batch'] / result['wall_s']:.2f}**" in row
            assert f"{result['periods_mean']:.0f} ({result['periods_max']:.0f})" in row
            assert result["periods_mean"] > 2423  # a learner's ten laps take longer
        else:
            assert "at most" in row and "(2,423 periods each)" in row
    best = max(complete, key=lambda r: r["experiments_per_s"])
    verdict = next(line for line in section if line.startswith("Best: "))
    assert f"{best['experiments_per_s']:.2f} complete ten-lap experiments/s" in verdict
    assert ("not met" in verdict) == (best["experiments_per_s"] < 20)


def test_without_complete_rows_it_reports_no_experiment_rate():
    results = copy.deepcopy(RESULTS)
    results["throughput"] = [r for r in results["throughput"] if not r.get("complete")]
    section = _throughput_section(results)
    assert not any(line.startswith("Best: ") for line in section)
    assert any("no experiment rate" in line for line in section)


def test_the_chunks_efficiency_counts_each_chunk_at_its_longest_run():
    from benchmarks.throughput import chunk_efficiency

    def chunks(*args):
        return chunk_efficiency(*args, schedule="chunks")

    # one device, chunks of 2: (1, 2) runs 2 periods twice, (3, 4) 4 twice: 10 of 12 driven
    assert chunks([1, 2, 3, 4], 1, 2) == 10 / 12
    # equal runs waste nothing, however chunked; a run repeated to fill the devices does
    assert chunks([5] * 6, 2, 2) == 1.0 == chunks([5] * 6, 1, 4)
    assert chunks([5] * 7, 2, 3) == 7 / 8
    # two devices of 3 (the last run repeated once), chunks of 2 then 1:
    # device 0 (1, 1)(4): 2 + 4, device 1 (2, 2)(2 repeated): 4 + 2; 10 driven of 12
    assert chunks([1, 1, 4, 2, 2], 2, 2) == 10 / 12


def test_the_queue_efficiency_counts_the_slots_until_the_last_run_ends():
    from benchmarks.throughput import chunk_efficiency

    # two slots: the long run in one, the four short ones after each other in the other,
    # both done at 4: nothing wasted, where chunks of 2 run (4, 1)(1, 1)(1): 8 of 11
    assert chunk_efficiency([4, 1, 1, 1, 1], 1, 2) == 1.0
    assert chunk_efficiency([4, 1, 1, 1, 1], 1, 2, schedule="chunks") == 8 / 11
    # (1, 2) start; 3 takes the slot free at 1 (to 4), 4 the one free at 2 (to 6): 10 of 12
    assert chunk_efficiency([1, 2, 3, 4], 1, 2) == 10 / 12
    # a share smaller than the slots runs in as many slots as it has runs
    assert chunk_efficiency([3, 5], 1, 32) == 8 / 10


def test_gpu_rows_are_reported_apart_from_the_cores_target():
    """A run that also timed a GPU gives the CPU's best against the target and the GPU's
    best beside it; a run without GPU rows says that JAX saw none."""
    assert any("JAX saw no GPU" in line for line in _throughput_section(RESULTS))
    results = copy.deepcopy(RESULTS)
    cpu_best = max(
        (r for r in results["throughput"] if r.get("complete")),
        key=lambda r: r["experiments_per_s"],
    )
    gpu = dict(cpu_best, platform="gpu", devices=1, config="paper, complete ten laps, on a gpu")
    gpu["experiments_per_s"] = 10 * cpu_best["experiments_per_s"] + 25.0
    gpu["wall_s"] = gpu["batch"] / gpu["experiments_per_s"]
    results["throughput"].append(gpu)
    section = _throughput_section(results)
    verdict = next(line for line in section if line.startswith("Best: "))
    # the CPU's rate decides the target even when the GPU's is far above 20
    assert f"Best: {cpu_best['experiments_per_s']:.2f} complete" in verdict
    assert ("not met" in verdict) == (cpu_best["experiments_per_s"] < 20)
    assert f"On the GPU: {gpu['experiments_per_s']:.2f} complete" in verdict
    assert "JAX saw no GPU" not in verdict


def test_a_gpu_vmaps_each_devices_share_as_one_chunk():
    from benchmarks.throughput import CHUNK, chunk_for

    assert chunk_for("cpu", 1024, 2) == CHUNK and chunk_for("cpu", 8, 2) == 4
    assert chunk_for("gpu", 1024, 1) == 1024 and chunk_for("gpu", 1025, 2) == 513
