# Heatskin scaled out: Redis, one API, several workers, one shared data volume.
# The API and workers find Redis through HEATSKIN_REDIS_URL; the API starts no workers itself.
# Profile s3, without a shared disk: `docker compose --profile s3 up api-s3 worker-s3` runs the API
# (port 8001) and workers on MinIO, with only Redis and the bucket in common.

x-s3-environment: &s3-environment
  HEATSKIN_REDIS_URL: redis://redis:6379/0
  HEATSKIN_STORAGE_URL: s3://heatskin/blobs
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY_ID:-heatskin}
  AWS_SECRET_ACCESS_KEY: ${S3_SECRET_ACCESS_KEY:-heatskin-secret}
  AWS_DEFAULT_REGION: us-east-1

x-s3-depends: &s3-depends
  redis:
    condition: service_healthy
  bucket:
    condition: service_completed_successfully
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

  minio:
    profiles: ["s3"]
    image: minio/minio
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: ${S3_ACCESS_KEY_ID:-heatskin}
      MINIO_ROOT_PASSWORD: ${S3_SECRET_ACCESS_KEY:-heatskin-secret}
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s

  bucket:
    profiles: ["s3"]
    image: minio/mc
    entrypoint: ["sh", "-c"]
    command:
      - mc alias set store http://minio:9000 "$$AWS_ACCESS_KEY_ID" "$$AWS_SECRET_ACCESS_KEY" && mc mb --ignore-existing store/heatskin
    environment: *s3-environment
    depends_on:
      minio:
        condition: service_healthy

  api-s3:
    profiles: ["s3"]
    build: .
    command: ["heatskin", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    environment: *s3-environment
    ports:
      - "8001:8000"
    depends_on: *s3-depends

  worker-s3:
    profiles: ["s3"]
    build: .
    command: ["heatskin", "worker"]
    environment: *s3-environment
    depends_on: *s3-depends
    healthcheck:
      disable: true
    stop_grace_period: 10m
    deploy:
      replicas: 2

volumes:
  redis-data:
  heatskin-data:
  minio-data:
