"""After a flight: metrics, logs, plots, the paper's tables and experiments, reports."""
