# One image for the HTTP service and the workers (docker-compose.yml picks the command).
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Open3D needs libusb/libGL/libgomp at import; scikit-sparse builds against
# SuiteSparse (CHOLMOD) with a C compiler.
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
        libusb-1.0-0 libgl1 libgomp1 libsuitesparse-dev build-essential \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY hks ./hks
COPY api_schemas ./api_schemas
COPY jobs ./jobs
COPY service ./service
COPY worker ./worker
COPY synthetic ./synthetic
RUN pip install .

# non-root; /data is the artifact store (a named volume copies this ownership)
RUN useradd --create-home --uid 10001 hks \
 && mkdir -p /data /app/numba-cache \
 && chown hks:hks /data /app/numba-cache
USER hks
# numba only uses a cache directory it can write to: give the runtime user one,
# and fill it now, so that no work-horse compiles the kernels again
ENV NUMBA_CACHE_DIR=/app/numba-cache \
    DATA_DIR=/data \
    HOST=0.0.0.0 \
    PORT=8000
RUN python -c "from synthetic import shapes; from hks.pipeline import AnalysisParams, analyze_points; analyze_points(shapes.sphere(1500), AnalysisParams(n_eigenpairs=8, n_scales=4))"
# the inspection kernels too (normals, mesh orientation, BVH, signed distance)
RUN python -c "from synthetic import parts, shapes; from hks.normals import oriented_normals; from hks.inspection import MeshSurface, PointSurface; p = shapes.sphere(500); PointSurface(p, oriented_normals(p)).signed_distance(p[:9]); MeshSurface(*parts.rounded_box_mesh(fillet_radius=1.0, edge_length=0.5)).signed_distance(p[:9])"
VOLUME ["/data"]
EXPOSE 8000

CMD ["python", "-m", "service.serve", "--factory", "service.app:app_from_env", "--host", "0.0.0.0", "--port", "8000"]
