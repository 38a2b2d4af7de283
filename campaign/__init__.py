"""Flight-envelope campaigns: thousands of seeded in-process closed-loop flights, on Dask."""
