"""Prefect plumbing the commands and flows share: the local server every command uses, where a stage's tasks run
(threads, processes, a Dask or Ray cluster), and the task runs of a flow run as the API reports them."""
