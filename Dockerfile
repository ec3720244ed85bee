# One image for the API, the workers and the migration step (see docker-compose.yml).
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends \
        libpango-1.0-0 libpangoft2-1.0-0 libharfbuzz0b libharfbuzz-subset0 fonts-dejavu-core \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY requirements.lock ./
RUN pip install --no-cache-dir -r requirements.lock
COPY . .
RUN pip install --no-cache-dir --no-deps .
RUN useradd --create-home lvmcal
USER lvmcal
EXPOSE 8000
CMD ["lvmcal", "api", "--host", "0.0.0.0", "--port", "8000"]
