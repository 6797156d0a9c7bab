# docker compose up --build --scale worker=N
# Workers share the cores of the host: give each WORKER_THREADS ~= cores / N.
services:
  redis:
    image: redis:7.2-bookworm
    # same policy as jobs/redis_server.py: AOF fsynced every second, and refuse
    # writes when full rather than evict job state
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec",
              "--maxmemory", "1gb", "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  service:
    build: .
    image: hks-service:latest
    command: ["python", "-m", "service.serve", "--factory", "service.app:app_from_env",
              "--host", "0.0.0.0", "--port", "8000"]
    environment:
      REDIS_URL: redis://redis:6379/0
      DATA_DIR: /data
      MAX_UPLOAD_BYTES: ${MAX_UPLOAD_BYTES:-536870912}
      JOB_TIMEOUT_S: ${JOB_TIMEOUT_S:-3600}
      JOB_RETRIES: ${JOB_RETRIES:-2}
      # the deployment refuses to start without station keys (service/auth.py):
      # API_KEYS="station-1:<sha256>:<tenant>:station,..." from
      # `python -m service.auth new station-1 --tenant <factory> --role station`
      REQUIRE_API_KEYS: "true"
      API_KEYS: ${API_KEYS:?set API_KEYS (python -m service.auth new <station>)}
      MAX_ACTIVE_JOBS: ${MAX_ACTIVE_JOBS:-1000}
      MAX_ACTIVE_JOBS_PER_CLIENT: ${MAX_ACTIVE_JOBS_PER_CLIENT:-100}
    ports:
      - "${PORT:-8000}:8000"
    volumes:
      - artifacts:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    # the same image as the service (built once: the second build is all cache)
    build: .
    image: hks-service:latest
    # no ports, no container_name: scales with --scale worker=N; each container
    # is one supervised RQ worker forking a work-horse per job
    command: ["python", "-m", "worker.main", "--workers", "1", "--grace", "50"]
    environment:
      REDIS_URL: redis://redis:6379/0
      DATA_DIR: /data
      WORKER_THREADS: ${WORKER_THREADS:-1}
      WORKER_MEMORY_LIMIT_MB: ${WORKER_MEMORY_LIMIT_MB:-12288}
    volumes:
      - artifacts:/data
    depends_on:
      redis:
        condition: service_healthy
    # warm shutdown: a running job gets --grace seconds to finish, else it is
    # retried by another worker
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  redis-data:
  artifacts:
