# ReefMapGS run configuration: every knob, with its meaning and unit.
# One section per stage. Unknown keys and bad values are errors that name the key.
# Override any value from the command line: reefmap run ... --set section.key=value

run:                         # how the run executes; changes no result, keys no cache
  task_runner: threads       # threads | dask (pip install 'reefmapgs[dask]'; needs a Prefect server for processes)
  max_workers: 2             # workers for per-frame stages (threads, or Dask workers)
  on_bad_frame: skip         # skip: record an unreadable frame with its reason and go on | fail: stop the run
  progress: auto             # auto (bar on a terminal, log lines when piped) | bar | log | off
  log_level: INFO            # DEBUG | INFO | WARNING | ERROR
  verify_artifacts: true     # re-hash every file of a cached artifact before reusing it

ingest:                      # survey folder -> sensor tables on the common clock
  max_gap_warn_s: 1.0        # [s] warn about gaps longer than this in a sensor stream
