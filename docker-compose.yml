# The container route: `docker compose up` runs the plant, the controller and the rerun web
# viewer as three services sharing one session config (docker/session.toml).
# Inside the compose network the plant must listen on all interfaces (it warns about it);
# the ports published to the host are bound to 127.0.0.1 only.
services:
  plant:
    build: .
    command: ["python", "-m", "plant_server", "--config", "/config/session.toml",
              "--host", "0.0.0.0", "--port", "50001"]
    volumes:
      - ./docker/session.toml:/config/session.toml:ro
    ports:
      - "127.0.0.1:50001:50001"

  controller:
    build: .
    command: ["python", "-m", "controller_target", "--config", "/config/session.toml",
              "--connect", "plant:50001", "--admin-host", "0.0.0.0", "--admin-port", "50002"]
    volumes:
      - ./docker/session.toml:/config/session.toml:ro
    depends_on:
      - plant
    ports:
      - "127.0.0.1:50002:50002"

  viewer:
    build: .
    command: ["python", "-m", "rerun", "--serve-web", "--bind", "0.0.0.0", "--web-viewer-port", "9090",
              "--port", "9876"]
    ports:
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9876:9876"
