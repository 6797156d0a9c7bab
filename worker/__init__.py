"""The worker: claims analysis jobs from RQ and runs the hks pipeline.

Nothing is imported here: ``python -m worker.main`` must set the BLAS/OpenMP
thread counts before numpy is loaded.
"""
