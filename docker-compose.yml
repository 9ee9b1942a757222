# A run of consensus-slam in containers: a Zenoh router between them, the world, four
# agents, the recorder writing to a volume and the live dashboard. Every process is a
# client of the router (deploy/zenoh/client-auth.json5) and logs in as itself, so the
# router's policy (deploy/zenoh/router-auth.json5) applies to everything it says.
#
#   docker compose up --build -d && docker compose attach dashboard
#
# More robots: copy an agent service with the next id (its --id and user), add the robot
# to the scenario, and its user to deploy/zenoh/credentials.txt and the router's policy.
# Passwords: set CSLAM_PASSWORD_<USER> (e.g. in a .env file); the defaults are the
# examples of credentials.txt, for trying it out only.

x-cslam: &cslam
  build: .
  image: consensus-slam:latest
  depends_on: [zenoh-router]
  restart: on-failure  # an agent started again rejoins the run as a fresh robot
  volumes:
    - ./deploy/zenoh/client-auth.json5:/etc/cslam/zenoh.json5:ro

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router-auth.json5"]
    ports: ["7447:7447"]
    environment:  # a receive thread per link lost at once (each closes with a 10 s linger)
      ZENOH_RUNTIME: "(rx: (worker_threads: 16))"
    volumes:
      - ./deploy/zenoh/router-auth.json5:/etc/zenoh/router-auth.json5:ro
      - ./deploy/zenoh/credentials.txt:/etc/zenoh/credentials.txt:ro

  world:
    <<: *cslam
    command: [world, --scenario=paper, --run=demo, --expect-recorder, --join-timeout=300,
              --zenoh-config=/etc/cslam/zenoh.json5, --connect=tcp/zenoh-router:7447,
              --connect-timeout=30]
    environment:
      CSLAM_ZENOH_USER: world
      CSLAM_ZENOH_PASSWORD: ${CSLAM_PASSWORD_WORLD:-change-me-world}

  recorder:
    <<: *cslam
    command: [record, --run=demo, --out=/data/results/demo, --resume, --no-progress,
              --join-timeout=300, --zenoh-config=/etc/cslam/zenoh.json5,
              --connect=tcp/zenoh-router:7447, --connect-timeout=30]
    environment:
      CSLAM_ZENOH_USER: recorder
      CSLAM_ZENOH_PASSWORD: ${CSLAM_PASSWORD_RECORDER:-change-me-recorder}
    volumes:
      - ./deploy/zenoh/client-auth.json5:/etc/cslam/zenoh.json5:ro
      - results:/data/results

  dashboard:
    <<: *cslam
    command: [dashboard, --run=demo, --zenoh-config=/etc/cslam/zenoh.json5,
              --connect=tcp/zenoh-router:7447, --connect-timeout=300]
    tty: true
    stdin_open: true
    environment:
      CSLAM_ZENOH_USER: operator
      CSLAM_ZENOH_PASSWORD: ${CSLAM_PASSWORD_OPERATOR:-change-me-operator}

  agent-1:
    <<: *cslam
    command: [agent, --id=1, --run=demo, --join-timeout=300,
              --zenoh-config=/etc/cslam/zenoh.json5, --connect=tcp/zenoh-router:7447,
              --connect-timeout=30]
    environment:
      CSLAM_ZENOH_USER: robot1
      CSLAM_ZENOH_PASSWORD: ${CSLAM_PASSWORD_ROBOT1:-change-me-robot1}

  agent-2:
    <<: *cslam
    command: [agent, --id=2, --run=demo, --join-timeout=300,
              --zenoh-config=/etc/cslam/zenoh.json5, --connect=tcp/zenoh-router:7447,
              --connect-timeout=30]
    environment:
      CSLAM_ZENOH_USER: robot2
      CSLAM_ZENOH_PASSWORD: ${CSLAM_PASSWORD_ROBOT2:-change-me-robot2}

  agent-3:
    <<: *cslam
    command: [agent, --id=3, --run=demo, --join-timeout=300,
              --zenoh-config=/etc/cslam/zenoh.json5, --connect=tcp/zenoh-router:7447,
              --connect-timeout=30]
    environment:
      CSLAM_ZENOH_USER: robot3
      CSLAM_ZENOH_PASSWORD: ${CSLAM_PASSWORD_ROBOT3:-change-me-robot3}

  agent-4:
    <<: *cslam
    command: [agent, --id=4, --run=demo, --join-timeout=300,
              --zenoh-config=/etc/cslam/zenoh.json5, --connect=tcp/zenoh-router:7447,
              --connect-timeout=30]
    environment:
      CSLAM_ZENOH_USER: robot4
      CSLAM_ZENOH_PASSWORD: ${CSLAM_PASSWORD_ROBOT4:-change-me-robot4}

volumes:
  results:
