# submitit's local executor (hydra-submitit-launcher): each job of a multirun in its own process on this machine,
# through the same code path as SLURM — a way to try a cluster launch locally:
#   python -m handpose.train -m hydra/launcher=submitit_local +experiment=smoke seed=1,2
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60
cpus_per_task: null
gpus_per_node: null   # CPU jobs here; a GPU machine: hydra.launcher.gpus_per_node=1
tasks_per_node: 1
mem_gb: null
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
