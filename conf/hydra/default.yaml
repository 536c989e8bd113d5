# Run folders are timestamped to the microsecond so parallel launches never collide. A single run lands under its
# task (outputs/<task_name>/runs/<time>); a multirun in one folder (outputs/multiruns/<time>/<job number>) whatever
# its jobs run, each job's summary.json naming its task and overrides (python -m handpose.report reads them).
# `resume=RUN` runs in RUN itself (its .hydra/ kept; the resume command's config in .hydra/resume_<time>).
run:
  dir: ${handpose_run_dir:${resume},${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S_%f}}
output_subdir: ${handpose_hydra_subdir:${resume}}
sweep:
  dir: ${paths.log_dir}/multiruns/${now:%Y-%m-%d_%H-%M-%S_%f}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  root:
    level: INFO
