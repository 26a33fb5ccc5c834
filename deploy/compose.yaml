# The distributed job service: Redis, one API host and two worker hosts sharing one results volume.
#   docker build -t modpkm-cnc .  &&  docker compose -f deploy/compose.yaml up --scale worker=2
# On separate machines: run each service on its own host, point --broker at the Redis host, and mount
# the same shared folder (NFS or the like) as /data on the API and every worker host.
services:
  redis:
    image: redis:7
    # Append-only file, fsynced at every write: a restart of Redis loses no accepted job.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "always", "--save", ""]
    volumes: ["redis-data:/data"]
    # Keep Redis private to the service's hosts: Celery sub-tasks carry pickles.

  api:
    image: modpkm-cnc
    command: ["modpkm-cnc", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data",
              "--backend", "celery", "--broker", "redis://redis:6379/0"]
    ports: ["8000:8000"]
    environment:
      MODPKM_API_KEY: change-me
    volumes: ["results:/data"]
    depends_on: [redis]

  worker:
    image: modpkm-cnc
    # One job at a time per host; its runs are planned by every CPU of every worker host.
    command: ["modpkm-cnc", "worker", "--broker", "redis://redis:6379/0", "--data-dir", "/data",
              "--jobs", "1"]
    volumes: ["results:/data"]
    depends_on: [redis]
    healthcheck:
      disable: true  # the image's check asks for the API, which a worker host does not serve

volumes:
  redis-data:
  results:
