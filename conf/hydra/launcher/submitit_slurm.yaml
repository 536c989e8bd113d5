# SLURM through submitit (hydra-submitit-launcher): every job of a multirun is one element of a SLURM job array.
#   python -m handpose.train -m hydra/launcher=submitit_slurm +experiment=table3/fc,table3/fc_critic seed=1,2,3 \
#       budget=paper data=stb data.root=/data/STB hand_model.path=/path/to/MANO_RIGHT.pkl \
#       hydra.launcher.partition=gpu hydra.launcher.timeout_min=1440
# One task per GPU: tasks_per_node and gpus_per_node follow trainer.devices, so `trainer=ddp trainer.devices=4`
# asks for 4 GPUs and 4 tasks and Lightning's SLURM environment makes each task one DDP rank (never `ddp_spawn`
# under SLURM). Requeue: submitit asks SLURM for USR2 `signal_delay_s` before the time limit (and on preemption)
# and then resubmits the job (time-outs up to `max_num_timeout` times); the job starts again in the same folder and,
# with `reuse_stages=true`, skips the stages it had finished (the interrupted stage starts over). Every value below
# can be overridden as hydra.launcher.<key>=...
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 720            # minutes per job; raise it for budget=paper (3 × 100 epochs)
cpus_per_task: 8            # data-loader workers (data.num_workers) + 1
gpus_per_node: ${oc.select:trainer.devices,1}
tasks_per_node: ${oc.select:trainer.devices,1}
mem_gb: 64
nodes: ${oc.select:trainer.num_nodes,1}
name: handpose-${hydra.job.name}
stderr_to_stdout: true
partition: null
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 3
additional_parameters: {}
array_parallelism: 64       # jobs of the array running at once
setup: null                 # shell lines run before each job, e.g. ["module load cuda", "source .venv/bin/activate"]
