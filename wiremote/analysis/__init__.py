"""What a run means: the metrics, the one summary builder (`result.json`, `--json`), sweeps, tables
and figures.
"""
