# The same workflow on one machine: snakemake --profile workflow/profiles/local --config ...
cores: 2
default-resources:
  mem_mb: 8000
