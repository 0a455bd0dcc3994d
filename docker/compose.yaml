# One host: the service (REST on :8000, its embedded zenoh router on :7447) runs each job's
# robot, actor, learner and recorder as child processes, exactly as the integration tests
# run them as plain processes. The `remote` profile shows a robot/actor pair started by hand
# against the service's router, as they would run on another machine:
#   JOB=<job id> docker compose --profile remote up robot
services:
  hilserve:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: hilserve:latest
    command: ["serve"]
    ports: ["127.0.0.1:8000:8000", "7447:7447"]
    environment:
      HILSERVE_API_TOKEN: ${HILSERVE_API_TOKEN:-}
    volumes: ["hilserve-data:/data"]

  robot:
    profiles: ["remote"]
    image: hilserve:latest
    command: ["robot", "--job", "${JOB:?set JOB}", "--task", "lift", "--connect", "tcp/hilserve:7447"]
    depends_on: [hilserve]

volumes:
  hilserve-data: {}
