# Distributed deployment: API, scalable Celery workers, PostgreSQL, Redis, a migration step.
#   mkdir -p secrets && openssl rand -hex 32 > secrets/lvmcal_audit_key
#   docker compose run --rm migrate
#   docker compose run --rm api lvmcal keys create --site plant-1 --name admin --role admin
#       (prints the first admin key once; the API refuses to listen on 0.0.0.0 without keys)
#   docker compose up -d --scale worker=4
# More keys: POST /v1/keys with the admin key ({"name": "mes-cell-7", "roles": ["submitter"]}).
# The commands are the same ones the tests use (lvmcal migrate / api, celery ... worker).
# Database roles (deploy/postgres/roles.sql, docs/audit.md): `migrate` runs as lvmcal_owner,
# which owns the tables and their triggers; API and workers connect as lvmcal_app, which
# reads and writes rows only (no DELETE / TRUNCATE, owns nothing, cannot disable a trigger).
# The audit key signs the audit chain and lives outside the database: create it once with
#   mkdir -p secrets && openssl rand -hex 32 > secrets/lvmcal_audit_key
# Checkpoints of the chain head go to the `checkpoints` volume; copy them off this host.
x-app-env: &app-env
  LVMCAL_DATABASE_URL: postgresql+psycopg://lvmcal_app:lvmcal_app@postgres:5432/lvmcal
  LVMCAL_BROKER_URL: redis://redis:6379/0
  LVMCAL_JOB_TIME_LIMIT_S: "600"
  LVMCAL_AUDIT_KEY_FILE: /run/secrets/lvmcal_audit_key
  LVMCAL_AUDIT_KEY_CREATE: "false"
  LVMCAL_AUDIT_CHECKPOINT_DIR: /var/lib/lvmcal/audit-checkpoints

x-app: &app
  build: .
  image: lvmcal:latest
  environment: *app-env
  secrets: [lvmcal_audit_key]
  volumes: ["checkpoints:/var/lib/lvmcal/audit-checkpoints"]
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: postgres           # superuser: first start only (runs roles.sql)
      POSTGRES_PASSWORD: postgres
      POSTGRES_DB: lvmcal
    volumes:
      - "pgdata:/var/lib/postgresql/data"
      - "./deploy/postgres/roles.sql:/docker-entrypoint-initdb.d/10-roles.sql:ro"
    healthcheck:
      # over TCP: the image's init server (running roles.sql) listens on the socket only
      test: ["CMD-SHELL", "pg_isready -h 127.0.0.1 -U postgres -d lvmcal"]
      interval: 5s
      timeout: 3s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes: ["redisdata:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    <<: *app
    environment:
      <<: *app-env
      LVMCAL_DATABASE_URL: postgresql+psycopg://lvmcal_owner:lvmcal_owner@postgres:5432/lvmcal
      LVMCAL_DB_APP_ROLE: lvmcal_app      # granted rows-only access by the migrations
    command: ["lvmcal", "migrate"]
    restart: "no"
    depends_on:
      postgres: {condition: service_healthy}

  api:
    <<: *app
    command: ["lvmcal", "api", "--host", "0.0.0.0", "--port", "8000"]
    ports: ["8000:8000"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/v1/health/ready').status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 10

  worker:
    # both queues, jobs first (lvmcal, then lvmcal.reports: the HTML / PDF documents);
    # a deployment may split them into job workers (-Q lvmcal) and report workers
    <<: *app
    command: ["celery", "-A", "workers.celery_app", "worker", "--loglevel", "INFO",
              "--concurrency", "2", "-Q", "lvmcal,lvmcal.reports"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD-SHELL", "celery -A workers.celery_app inspect ping -d celery@$$HOSTNAME"]
      interval: 30s
      timeout: 10s
      retries: 5

volumes:
  pgdata:
  redisdata:
  checkpoints:

secrets:
  lvmcal_audit_key:
    file: ./secrets/lvmcal_audit_key
