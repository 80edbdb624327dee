"""The pieces of ``scripts/benchmark.py`` (the CLI: options, section dispatch, table and JSON output).

Modules, one per part of the benchmark:
  common   shared plumbing: result-line prefix, dtype tables, machine description, timing of a step,
           peak memory, the backend flags and autocast of a case
  peak     the machine's measured GEMM peak per compute dtype (what FLOP rates are compared with)
  network  the ``model`` section and the network cases every section times: inputs, model, FLOPs,
           the timed step, case specs and FLOP-rate bookkeeping
  levers   the ``levers`` section: speed options on/off as speed-ups, autocast accuracy
  data     the ``data`` section: loader epochs with and without the pose cache, PnP per pair; the
           ``poses`` section: per-frame feature reuse vs per-pair PnP, pose tables, the loader with them
  train    the ``train`` section: seconds of real training (dense or sparse+photo) through the loader
  runner   runs cases isolated (one ``scripts/benchmark.py --worker-spec`` process each) or inline
  report   the targets and the printed table
  gpu_check  the prepared GPU check behind ``scripts/gpu_check.sh`` (its own CLI: steps, budget, report)
"""
