# Locus on PostgreSQL with four workers, Redis fanning fixes out to every worker's websockets,
# and Mosquitto for MQTT gateways. Passwords come from .env (copy .env.example and change them).
#   cp .env.example .env && docker compose up -d --build
#   docker compose exec locus locus auth create-key --name admin --scope admin
#   then open http://127.0.0.1:8000/ and sign in with that key
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: locus
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-change-me}
      POSTGRES_DB: locus
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U locus -d locus"]
      interval: 2s
      retries: 30

  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 2s
      retries: 30

  mosquitto:
    image: eclipse-mosquitto:2
    volumes:
      - ./deploy/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
    ports:
      - "1883:1883"
    healthcheck:
      test: ["CMD-SHELL", "mosquitto_sub -t '$$SYS/broker/uptime' -C 1 -W 2 || exit 1"]
      interval: 5s
      retries: 20

  locus:
    build: .
    image: locus:latest
    command: ["serve", "--workers", "4"]
    environment:
      LOCUS_DATABASE_URL: postgresql://locus:${POSTGRES_PASSWORD:-change-me}@db:5432/locus
      LOCUS_REDIS_URL: redis://redis:6379/0
      LOCUS_MQTT_URL: mqtt://mosquitto:1883
      LOCUS_LOG_LEVEL: info
      LOCUS_ALLOWED_ORIGINS: ${LOCUS_ALLOWED_ORIGINS:-}
    ports:
      - "8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/api/v1/ready', timeout=4).status != 200)"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 3
    depends_on:
      db:
        condition: service_healthy
      redis:
        condition: service_healthy
      mosquitto:
        condition: service_healthy

volumes:
  pgdata:
