"""``rtctrl study``: a fair test of the paper's claim over disturbance models and paired seeds.

* :mod:`rtctrl.study.plan`     the runs: kind x disturbance x seed, each with its undisturbed twin;
  the disturbance specs of ``--disturbances``; the cache key of a run;
* :mod:`rtctrl.study.runs`     one run (the function the workers execute) and the run cache;
* :mod:`rtctrl.study.engine`   execution: in this process, on a Dask LocalCluster or on an
  existing scheduler; progress bar; a failed run is reported, the rest go on;
* :mod:`rtctrl.study.analysis` disturbance-induced metrics, RMS of z, t-intervals, paired differences;
* :mod:`rtctrl.study.outputs`  runs.csv, summary.csv, disturbances.json, report.md, figures.

Offline tool (not RT). Layer: the assembly, the comparison and below.
"""
