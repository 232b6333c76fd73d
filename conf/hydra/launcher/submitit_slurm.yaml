# @package hydra.launcher
# SLURM through submitit (hydra-submitit-launcher==1.2.0): the same sweep on a cluster, unchanged:
#   thor2-run -m experiment=uwis_table2 seed=2019,2020,2021,2022,2023 hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=gpu trainer=gpu hydra.launcher.gpus_per_node=1
# Keys = the plugin's SlurmQueueConf fields.
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 600
cpus_per_task: 4
gpus_per_node: null
tasks_per_node: 1
mem_gb: 32
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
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
max_num_timeout: 0
additional_parameters: {}
array_parallelism: 256
setup: null
