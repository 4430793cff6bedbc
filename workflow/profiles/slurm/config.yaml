# Slurm through snakemake-executor-plugin-slurm: one Slurm job per case.
#   pip install snakemake snakemake-executor-plugin-slurm
#   snakemake -s workflow/Snakefile --profile workflow/profiles/slurm --config cases=DIR out=OUT
executor: slurm
jobs: 50
latency-wait: 60
default-resources:
  slurm_partition: ""    # your partition (empty: the cluster's default)
  slurm_account: ""      # your account, where the cluster needs one
  mem_mb: 8000
  runtime: 15            # minutes per case
  cpus_per_task: 1
set-resources:
  summary:
    mem_mb: 1000
    runtime: 5
