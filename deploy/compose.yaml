# activeface on one host: PostgreSQL, two recognition service replicas behind nginx (TLS), a
# Zenoh router (mutual TLS, access control), one simulated drone, its edge process, Prometheus
# and Grafana. Before the first start (docs/deploy.md, "Compose"): the development certificates
# (deploy/tls/make-dev-certs.sh), deploy/.env with POSTGRES_PASSWORD, and the keys in
# deploy/secrets/. Then, from the repository root:
#   docker compose -f deploy/compose.yaml up --build
# Ports are published on the host's loopback only; see docs/deploy.md for a fleet.

x-hardening: &hardening
  restart: unless-stopped
  security_opt:
    - no-new-privileges:true
  cap_drop:
    - ALL

# The two replicas are one service definition; each has its own data dir (server.lock allows
# one process per data dir) and both share the gallery (PostgreSQL) and the keys file.
x-server: &server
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
    # The password comes from deploy/.env (never committed): compose refuses to start without.
    ACTIVEFACE_GALLERY: "postgresql://activeface:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env (docs/deploy.md)}@postgres:5432/activeface"
    # One keys file for both replicas, on a shared volume: a key added, rotated or revoked with
    # `activeface keys` is used by both at once.
    ACTIVEFACE_KEYS_FILE: /var/lib/activeface-keys/keys.json
    # Clients reach the replicas through nginx's TLS only: the dashboard cookie is Secure.
    ACTIVEFACE_COOKIE_SECURE: "true"
  depends_on:
    postgres:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "python", "/opt/activeface/healthcheck.py", "server"]
    interval: 15s
    timeout: 5s
    retries: 3
    start_period: 60s

services:
  postgres:
    <<: *hardening
    image: postgres:17.5-bookworm
    # The image's entrypoint starts as root to own the data dir, then runs as postgres.
    cap_add: [CHOWN, DAC_OVERRIDE, FOWNER, SETGID, SETUID]
    environment:
      POSTGRES_USER: activeface
      POSTGRES_DB: activeface
      POSTGRES_PASSWORD: "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env (docs/deploy.md)}"
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      # Over TCP: the server the image runs while it initialises listens on its socket only,
      # so the check passes once the real server is up.
      test: ["CMD", "pg_isready", "--host", "127.0.0.1", "--username", "activeface", "--dbname", "activeface"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 30s

  server-1:
    <<: *server
    volumes:
      - server-1-data:/var/lib/activeface
      - server-keys:/var/lib/activeface-keys

  server-2:
    <<: *server
    volumes:
      - server-2-data:/var/lib/activeface
      - server-keys:/var/lib/activeface-keys

  nginx:
    <<: *hardening
    image: nginx:1.28.0
    # Unprivileged (the image's nginx user), read-only, its pid and temporary files in /tmp
    # (nginx.conf); no entrypoint scripts, they would rewrite the image's default config.
    user: "101:101"
    read_only: true
    tmpfs:
      - /tmp
    entrypoint: ["nginx", "-g", "daemon off;"]
    volumes:
      - ./nginx/nginx.conf:/etc/nginx/nginx.conf:ro
      - ./tls/dev/nginx.crt:/etc/nginx/tls/nginx.crt:ro
      - ./tls/dev/nginx.key:/etc/nginx/tls/nginx.key:ro
      - ./tls/dev/ca.crt:/etc/nginx/tls/ca.crt:ro
    ports:
      - "127.0.0.1:8443:8443"
      - "127.0.0.1:8080:8080"
    depends_on:
      server-1:
        condition: service_healthy
      server-2:
        condition: service_healthy
    healthcheck:
      # Through TLS to a replica's /healthz, as a client sees it.
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "--cacert", "/etc/nginx/tls/ca.crt", "https://localhost:8443/healthz"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 5s

  zenohd:
    <<: *hardening
    # Keep the router at the zenoh version the Python images install (eclipse-zenoh on PyPI).
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["--config", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./zenoh/router-tls.json5:/etc/zenoh/zenohd.json5:ro
      - ./tls/dev/ca.crt:/etc/zenoh/tls/ca.crt:ro
      - ./tls/dev/zenohd.crt:/etc/zenoh/tls/zenohd.crt:ro
      - ./tls/dev/zenohd.key:/etc/zenoh/tls/zenohd.key:ro
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      # The REST plugin, bound to the container's loopback (router-tls.json5).
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 5s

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
      # The drone side's certificate (CN drone-d1): the router lets it publish d1's camera.
      - ./zenoh/client-tls.json5:/etc/activeface/zenoh.json5:ro
      - ./tls/dev/ca.crt:/etc/activeface/tls/ca.crt:ro
      - ./tls/dev/drone-d1.crt:/etc/activeface/tls/client.crt:ro
      - ./tls/dev/drone-d1.key:/etc/activeface/tls/client.key:ro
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
      # Through the load balancer's TLS, with the development CA (httpx reads SSL_CERT_FILE).
      ACTIVEFACE_SERVER_URL: https://nginx:8443
      SSL_CERT_FILE: /etc/activeface/tls/ca.crt
      # A recognize-scope key (deploy/secrets/edge-d1.key, docs/deploy.md).
      ACTIVEFACE_API_KEY_FILE: /run/secrets/edge_d1_api_key
      ACTIVEFACE_MISSIONS: "0"
      ACTIVEFACE_MAX_STEPS: "400"
      ACTIVEFACE_ONNX_THREADS: "1"
      ACTIVEFACE_METRICS_PORT: "9101"
      ACTIVEFACE_ZENOH_CONFIG: /etc/activeface/zenoh.json5
    secrets:
      - edge_d1_api_key
    volumes:
      # The edge's certificate (CN edge-d1): the router lets it, and only it, command d1.
      - ./zenoh/client-tls.json5:/etc/activeface/zenoh.json5:ro
      - ./tls/dev/ca.crt:/etc/activeface/tls/ca.crt:ro
      - ./tls/dev/edge-d1.crt:/etc/activeface/tls/client.crt:ro
      - ./tls/dev/edge-d1.key:/etc/activeface/tls/client.key:ro
    depends_on:
      zenohd:
        condition: service_healthy
      nginx:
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
    # A metrics-scope key for scraping the replicas (deploy/secrets/prometheus-metrics.key).
    secrets:
      - prometheus_metrics_key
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
      # From deploy/.env (never committed): compose refuses to start without it.
      GF_SECURITY_ADMIN_PASSWORD: "${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in deploy/.env (docs/deploy.md)}"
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

# Keys printed by `activeface keys add` (docs/deploy.md), kept out of git in deploy/secrets/.
secrets:
  edge_d1_api_key:
    file: ./secrets/edge-d1.key
  prometheus_metrics_key:
    file: ./secrets/prometheus-metrics.key

volumes:
  postgres-data:
  server-1-data:
  server-2-data:
  server-keys:
  prometheus-data:
  grafana-data:
