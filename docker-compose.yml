# Heatskin scaled out: Redis, one API, several workers, one shared data volume.
# The API and workers find Redis through HEATSKIN_REDIS_URL; the API starts no workers itself.
services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 10s

  api:
    build: .
    command: ["heatskin", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    environment:
      HEATSKIN_REDIS_URL: redis://redis:6379/0
      HEATSKIN_DATA_DIR: /data
    ports:
      - "8000:8000"
    volumes:
      - heatskin-data:/data
    depends_on:
      redis:
        condition: service_healthy

  worker:
    build: .
    command: ["heatskin", "worker"]
    environment:
      HEATSKIN_REDIS_URL: redis://redis:6379/0
      HEATSKIN_DATA_DIR: /data
    volumes:
      - heatskin-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      disable: true
    stop_grace_period: 10m
    deploy:
      replicas: 2

volumes:
  redis-data:
  heatskin-data:
