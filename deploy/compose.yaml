# crowdpath with three replicas on one PostgreSQL store behind HAProxy.
#
#   docker compose -f deploy/compose.yaml up --build
#   curl http://localhost:8080/readyz
#
# Every replica answers for every field (the store and the build claims are shared); HAProxy
# sends each field's requests to one replica so that its trees stay warm (deploy/haproxy.cfg).
# Set CROWDPATH_API_KEYS (see docs/deployment.md, "Keys, tenants and limits") before exposing
# port 8080 beyond this machine.
name: crowdpath

x-replica: &replica
  build:
    context: ..
  image: crowdpath:latest
  restart: unless-stopped
  environment:
    CROWDPATH_DATABASE_URL: postgresql://crowdpath:crowdpath@db:5432/crowdpath
    CROWDPATH_API_KEYS: ${CROWDPATH_API_KEYS:-}
    CROWDPATH_LOG_LEVEL: info
  depends_on:
    db:
      condition: service_healthy

services:
  db:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: crowdpath
      POSTGRES_PASSWORD: crowdpath
      POSTGRES_DB: crowdpath
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "crowdpath", "-d", "crowdpath"]
      interval: 2s
      timeout: 3s
      retries: 30

  replica1: *replica
  replica2: *replica
  replica3: *replica

  haproxy:
    image: haproxy:2.6
    restart: unless-stopped
    ports:
      - "8080:8080"
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    depends_on:
      - replica1
      - replica2
      - replica3

volumes:
  db-data:
