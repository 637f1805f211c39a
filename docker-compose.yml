# The container route (docs/containers.md): `docker-compose up` (v1) or `docker compose up`
# (v2) runs the plant, the controller and the rerun web viewer; both programs stream to the
# viewer (http://127.0.0.1:9090). The plant and the controller run one image
# (hil-workbench:app), built once by the plant service; the viewer has its own small image.
# Inside the compose network the programs listen on all interfaces (they warn about it);
# the ports published to the host are bound to 127.0.0.1 only.
#
# Build settings come from the environment or a .env file beside this file:
#   HIL_BASE_IMAGE, HIL_VIEWER_BASE_IMAGE   base images (docker/base-image.sh builds one
#                                           without a registry)
#   HIL_PIP_INDEX_URL, HIL_PIP_EXTRA_INDEX_URL, HIL_EXTRA_CA_CERT   pip behind a proxy
# Restart policy (a rig): the plant and the viewer are equipment that stays on
# (unless-stopped); the controller restarts only when it fails (on-failure), so that a clean
# stop stays stopped and a crash or a lost plant brings the firmware back up.
x-build: &build
  context: .
  args:
    BASE_IMAGE: ${HIL_BASE_IMAGE:-python:3.11-slim}
    VIEWER_BASE_IMAGE: ${HIL_VIEWER_BASE_IMAGE:-debian:bookworm-slim}
    PIP_INDEX_URL: ${HIL_PIP_INDEX_URL:-}
    PIP_EXTRA_INDEX_URL: ${HIL_PIP_EXTRA_INDEX_URL:-}
    EXTRA_CA_CERT: ${HIL_EXTRA_CA_CERT:-}

services:
  viewer:
    image: hil-workbench:viewer
    build:
      <<: *build
      target: viewer
    restart: unless-stopped
    ports:
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9876:9876"
    healthcheck:
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/9090 && printf 'GET / HTTP/1.0\\r\\n\\r\\n' >&3 && head -n 1 <&3 | grep -q ' 200 '"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 30s

  plant:
    image: hil-workbench:app
    build:
      <<: *build
      target: app
    command: ["python", "-m", "plant_server", "--config", "/config/session.toml",
              "--host", "0.0.0.0", "--port", "50001"]
    volumes:
      - ./docker/session.toml:/config/session.toml:ro
    ports:
      - "127.0.0.1:50001:50001"
    restart: unless-stopped
    depends_on:
      viewer:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "hil-healthcheck", "listening", "50001"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 60s

  controller:
    image: hil-workbench:app
    command: ["python", "-m", "controller_target", "--config", "/config/session.toml",
              "--connect", "plant:50001", "--admin-host", "0.0.0.0", "--admin-port", "50002"]
    volumes:
      - ./docker/session.toml:/config/session.toml:ro
    environment:
      # the admin session token (changes need it, status/estop do not): set HIL_ADMIN_TOKEN
      # on the host (or in .env) and hil tune/start/reset there use the same one;
      # unset, the controller makes a random one inside the container (docs/containers.md)
      HIL_ADMIN_TOKEN: ${HIL_ADMIN_TOKEN:-}
    ports:
      - "127.0.0.1:50002:50002"
    restart: on-failure
    depends_on:
      plant:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "hil-healthcheck", "admin", "127.0.0.1:50002"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 60s
