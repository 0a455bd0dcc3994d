# One host: the service (REST on :8000) runs each job's robot, actor, learner and recorder as
# child processes, each job behind its own zenoh router on a port of 7447-7462 that admits
# only that job's processes (per-job credentials and access rules: docs/architecture.md,
# "Security and failure model"). The API leaves the container only with a token:
#   HILSERVE_API_TOKEN=$(openssl rand -hex 24) docker compose up hilserve
# The `remote` profile is a robot started by hand against a job's router, as it would run on
# another machine, with that job's credentials for user robot-0 (`hilserve jobs credentials
# JOB --user robot-0 --out robot.json`) and the job's router port:
#   JOB=<job id> PORT=<its port> CREDS=./robot.json docker compose --profile remote up robot
services:
  hilserve:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: hilserve:latest
    command: ["serve"]
    ports: ["127.0.0.1:8000:8000", "7447-7462:7447-7462"]
    environment:
      HILSERVE_API_TOKEN: ${HILSERVE_API_TOKEN:?set HILSERVE_API_TOKEN: the API listens beyond loopback}
    volumes: ["hilserve-data:/data"]

  robot:
    profiles: ["remote"]
    image: hilserve:latest
    command: ["robot", "--job", "${JOB:?set JOB}", "--task", "lift",
              "--connect", "tcp/hilserve:${PORT:?set PORT}", "--credentials", "/creds.json"]
    volumes: ["${CREDS:?set CREDS}:/creds.json:ro"]
    depends_on: [hilserve]

volumes:
  hilserve-data: {}
