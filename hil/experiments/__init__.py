"""Running many runs: the layer ``ddmr-hil paper``, ``sweep`` and ``tune`` share.

- :mod:`.record`: one result record per run (a failure is a record too).
- :mod:`.worker`: one worker: run a scenario (in-process or full stack),
  measure it, return its record; never raises.
- :mod:`.pool`: where the workers run: this process, local worker processes
  (one start method: spawn) or a Dask cluster; results come back as they finish.
- :mod:`.progress`: one progress display (rich on a terminal, a line per tenth
  otherwise), with an optional "best so far" field.
- the sweep's parts, one purpose each: :mod:`.spec` (the sweep file),
  :mod:`.sampling` (concrete samples from distributions), :mod:`.ledger`
  (resume: what is done), :mod:`.table` (the results table), and
  :mod:`.sweep` (the orchestration).
- :mod:`.tuning`: the tuning file and its orchestration (Optuna), on the same
  worker (measured by the sweep table's figures), pool and progress display.

The command lines stay in ``hil.sweep``, ``hil.paper`` and ``hil.tune``;
``hil.paper`` keeps its study files and verdicts, and hands its runs to the
same worker and pool.
"""
