# One image for the service, robots, actors and learners (they are all `hilserve` commands).
# The install step is the README's: `make setup` (uv + the locked dependencies).
FROM python:3.12-slim

RUN apt-get update && apt-get install -y --no-install-recommends \
        make libegl1 libgl1 libglib2.0-0 ca-certificates \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml uv.lock .python-version Makefile README.md ./
COPY service/ service/
COPY robot_io/ robot_io/
COPY learners/ learners/
COPY demos/ demos/
RUN make setup

ENV PATH="/app/.venv/bin:${PATH}" \
    MUJOCO_GL=egl \
    HILSERVE_DATA_DIR=/data \
    HILSERVE_HOST=0.0.0.0 \
    HILSERVE_ROUTER_HOST=0.0.0.0
VOLUME /data
EXPOSE 8000 7447-7462
ENTRYPOINT ["hilserve"]
CMD ["serve"]
