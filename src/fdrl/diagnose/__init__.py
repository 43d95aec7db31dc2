"""``fdrl diagnose``: the health of a representation before any RL, per (method, seed, client), held out.

``metrics`` (the numbers, pure), ``verdicts`` (thresholds and plain verdicts), ``loading`` (the exported pair as
callables, the held-out data), ``run_dir`` (a run directory's diagnosis), ``files`` (``diagnose.md`` and CSVs).
"""
