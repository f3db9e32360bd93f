"""The experiment machinery: results folders and files, checkpoints, many runs in parallel processes,
torchrun's ranks, the command line generated from RunConfig, reports, figures and videos."""
