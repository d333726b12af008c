# covplan behind one port (gRPC and REST). `docker compose -f docker/compose.yaml up --build`, after
# writing a token of at least 16 characters to docker/covplan-token (not committed).
services:
  covplan:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: covplan:latest
    ports:
      - "8080:8080"
    environment:
      COVPLAN_AUTH_TOKEN_FILE: /run/secrets/covplan-token
      COVPLAN_LOG_FORMAT: json
    secrets:
      - covplan-token
    volumes:
      # Missions and plan jobs (SQLite) outlive the container.
      - covplan-data:/var/lib/covplan
    restart: unless-stopped
    stop_grace_period: 10s

volumes:
  covplan-data:

secrets:
  covplan-token:
    file: ./covplan-token
