# One image for both programs (and the hil CLI): the plant and the controller are started
# as separate containers from it by docker-compose.yml.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY robot_model ./robot_model
COPY plant_server ./plant_server
COPY controller_target ./controller_target
COPY hil ./hil
RUN pip install --no-cache-dir .
ENTRYPOINT []
