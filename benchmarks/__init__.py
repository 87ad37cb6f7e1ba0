"""Benchmarks of palletd: ``make bench`` (``python -m benchmarks``) and the per-module scripts.

- :mod:`benchmarks.__main__` — the entry point: palletd per stage (named as
  the thesis' Table 4.4) against the full-frame baselines, on one core;
- :mod:`benchmarks.bench_pipeline` — the comparison itself and its worker processes;
- :mod:`benchmarks.baselines` — full-frame kiss-icp and Open3D point-to-point ICP;
- :mod:`benchmarks.render` — the markdown tables and ``docs/performance.md`` from a run's JSON;
- ``bench_estimator.py``, ``bench_simulator.py`` — quick per-module scripts.

Nothing here is imported by the appliance; Open3D (the ``bench`` extra) is optional.
"""

from pathlib import Path

#: the real ToF recording beside the repository (``../shared``, as the tests read it); absent on a machine without it
REAL_TOF = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real-tof-plastic-pallet"
