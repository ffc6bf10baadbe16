# activeface on one host: a Zenoh router, the recognition service, one simulated drone, its edge
# process, Prometheus and Grafana. From the repository root:
#   docker compose -f deploy/compose.yaml up --build
# Ports are published on the host's loopback only; see docs/deploy.md for a fleet.

x-hardening: &hardening
  restart: unless-stopped
  security_opt:
    - no-new-privileges:true
  cap_drop:
    - ALL

services:
  zenohd:
    <<: *hardening
    # Keep the router at the zenoh version the Python images install (eclipse-zenoh on PyPI).
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["--config", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/zenohd.json5:ro
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      # The REST plugin, bound to the container's loopback (router.json5).
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 5s

  server:
    <<: *hardening
    build:
      context: ..
      dockerfile: deploy/docker/server.Dockerfile
    image: activeface-server:0.1.0
    # The simulated people's own cut-off and detector (docs/humans.md).
    command: ["server", "--people", "simulated"]
    environment:
      ACTIVEFACE_HOST: 0.0.0.0
      ACTIVEFACE_PORT: "8000"
      ACTIVEFACE_DATA_DIR: /var/lib/activeface
      ACTIVEFACE_LOG_LEVEL: info
    volumes:
      # Gallery (SQLite) and the generated gallery key (api_key).
      - server-data:/var/lib/activeface
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "/opt/activeface/healthcheck.py", "server"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s

  sim:
    <<: *hardening
    build:
      context: ..
      dockerfile: deploy/docker/sim.Dockerfile
    image: activeface-sim:0.1.0
    command:
      - sim
      - --drone
      - d1
      - --human
      - /opt/activeface/people/seed_1
      - --person
      - "0"
      - --setup
      - "1"
      - --distance-m
      - "5"
    environment:
      # The health check reads the drone id and the zenoh config from here, like the drone.
      ACTIVEFACE_DRONE: d1
      ACTIVEFACE_ZENOH_CONFIG: /etc/activeface/zenoh.json5
    volumes:
      - ./zenoh/client.json5:/etc/activeface/zenoh.json5:ro
    depends_on:
      zenohd:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/opt/activeface/healthcheck.py", "--timeout-s", "5", "sim"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s

  edge:
    <<: *hardening
    build:
      context: ..
      dockerfile: deploy/docker/edge.Dockerfile
    image: activeface-edge:0.1.0
    command: ["edge"]
    environment:
      ACTIVEFACE_DRONE: d1
      ACTIVEFACE_CONTROLLER: policy
      ACTIVEFACE_POLICY: /opt/activeface/models/policy-setup1.onnx
      ACTIVEFACE_SERVER_URL: http://server:8000
      ACTIVEFACE_MISSIONS: "0"
      ACTIVEFACE_MAX_STEPS: "400"
      ACTIVEFACE_ONNX_THREADS: "1"
      ACTIVEFACE_METRICS_PORT: "9101"
      ACTIVEFACE_ZENOH_CONFIG: /etc/activeface/zenoh.json5
    volumes:
      - ./zenoh/client.json5:/etc/activeface/zenoh.json5:ro
    depends_on:
      zenohd:
        condition: service_healthy
      server:
        condition: service_healthy
      sim:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/opt/activeface/healthcheck.py", "edge"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 20s

  prometheus:
    <<: *hardening
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 10s

  grafana:
    <<: *hardening
    image: grafana/grafana:11.2.0
    environment:
      GF_SECURITY_ADMIN_USER: admin
      # Change it: `GRAFANA_ADMIN_PASSWORD=... docker compose up`, or in Grafana at first login.
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 15s
      timeout: 3s
      retries: 5
      start_period: 30s

volumes:
  server-data:
  prometheus-data:
  grafana-data:
