"""Running chains: the host driver of one run, ensembles in processes or on a Dask
cluster, checkpoints, run files and the study cache."""
