# Heatskin: one image for the API (`heatskin serve`) and the workers (`heatskin worker`).
FROM node:20-slim AS web
WORKDIR /web
COPY package.json package-lock.json ./
RUN npm ci --no-audit --no-fund --ignore-scripts

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    HEATSKIN_DATA_DIR=/data \
    HEATSKIN_WEB_VENDOR_DIR=/app/node_modules/three \
    HEATSKIN_DOCS_VENDOR_DIR=/app/node_modules/swagger-ui-dist
WORKDIR /app
COPY pyproject.toml README.md ./
COPY worker ./worker
COPY service ./service
COPY heatskin ./heatskin
COPY --from=web /web/node_modules/three ./node_modules/three
COPY --from=web /web/node_modules/swagger-ui-dist ./node_modules/swagger-ui-dist
RUN pip install --no-cache-dir . \
    && useradd --create-home --uid 10001 heatskin \
    && mkdir -p /data && chown heatskin /data
USER heatskin
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"
CMD ["heatskin", "serve", "--host", "0.0.0.0", "--port", "8000"]
