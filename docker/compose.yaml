# covplan as three replicas sharing one PostgreSQL, behind nginx (gRPC on 8080, REST on 8081):
#
#   head -c 32 /dev/urandom | base64 > docker/covplan-token        # clients send it as a bearer token
#   head -c 24 /dev/urandom | base64 > docker/postgres-password
#   docker compose -f docker/compose.yaml up --build
#
# Neither secret file is committed. Any replica serves any mission or plan job; one that dies loses its
# leases and the others take over its jobs and simulations (README, "Several replicas").
x-replica: &replica
  image: covplan:latest
  environment:
    COVPLAN_AUTH_TOKEN_FILE: /run/secrets/covplan-token
    COVPLAN_LOG_FORMAT: json
    COVPLAN_STORE: postgres://covplan@postgres:5432/covplan
    COVPLAN_STORE_PASSWORD_FILE: /run/secrets/postgres-password
  secrets:
    - covplan-token
    - postgres-password
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped
  stop_grace_period: 10s

services:
  covplan-1:
    <<: *replica
    build:
      context: ..
      dockerfile: docker/Dockerfile
  covplan-2: *replica
  covplan-3: *replica

  postgres:
    image: docker.io/library/postgres:16-bookworm
    environment:
      POSTGRES_USER: covplan
      POSTGRES_DB: covplan
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres-password
    secrets:
      - postgres-password
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "covplan", "-d", "covplan"]
      interval: 2s
      timeout: 2s
      retries: 30
    restart: unless-stopped

  proxy:
    image: docker.io/library/nginx:1.27-bookworm
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
      - "8081:8081"
    depends_on:
      - covplan-1
      - covplan-2
      - covplan-3
    restart: unless-stopped

volumes:
  postgres-data:

secrets:
  covplan-token:
    file: ./covplan-token
  postgres-password:
    file: ./postgres-password
