"""Job plumbing shared by the service and the worker (no HTTP, no numerics).

``keys``      every Redis key this project writes (RQ keeps its own ``rq:*`` keys)
``ids``       time-ordered identifiers
``records``   job and cloud records in Redis, with atomic state transitions
``store``     the artifact store: big per-point arrays as ``.npy`` files
``queue``     enqueueing, cancelling and reconciling with RQ
``settings``  settings common to the service and the worker
``errors``    this layer's error tree

Kept free of imports here so that ``python -m worker.main`` can set BLAS thread
counts before anything imports numpy.
"""
