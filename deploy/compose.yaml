# fedgrasp on one Docker host: one server and four sites (the `fed` federation, one scenario each),
# TLS and SuperNode authentication on. From the repository root:
#
#   python -m deploy.certs --out deploy/tls --san server --site prism-simple --site ycb-simple --site prism-clutter --site ycb-clutter
#   docker compose -f deploy/compose.yaml -p fedgrasp up --build
#
# The YCB sites need the YCB objects in the `ycb` volume first (deploy/README.md). Each container
# mounts its keys read-only under /keys; its entry point (deploy/entrypoint.sh, as root) copies them
# to the tmpfs /run/keys, readable by uid 1000 alone, and runs the command as uid 1000: the files in
# deploy/tls stay readable by their owner only. The sites reach the server as `server` on the
# internal network `federation`; nothing is published on the host. Port 9092 is nginx in the server
# container, passing Flower's Fleet API only (the SuperLink listens on the container's loopback; the
# container's own network keeps the host's users out, so --isolate no: engines' default seccomp
# profiles refuse the user namespace a private network needs).

x-site: &site
  build: {context: .., dockerfile: deploy/Dockerfile, target: client}
  image: fedgrasp-client
  depends_on: [server]
  networks: [federation]
  restart: "no"
  tmpfs: ["/run/keys:mode=0700"]

services:
  server:
    build: {context: .., dockerfile: deploy/Dockerfile, target: server}
    image: fedgrasp-server
    command: [server, --federation, deploy/federations/fed.toml, --run-dir, /runs/fed,
              --host, 0.0.0.0, --port, "9092",
              --tls-ca, /run/keys/ca.crt, --tls-cert, /run/keys/server.pem, --tls-key, /run/keys/server.key, --isolate, "no",
              --site-key, /run/keys/sites/prism-simple.pub, --site-key, /run/keys/sites/ycb-simple.pub,
              --site-key, /run/keys/sites/prism-clutter.pub, --site-key, /run/keys/sites/ycb-clutter.pub]
    volumes:
      - ./tls/ca.crt:/keys/ca.crt:ro
      - ./tls/server.pem:/keys/server.pem:ro
      - ./tls/server.key:/keys/server.key:ro
      - ./tls/sites/prism-simple.pub:/keys/sites/prism-simple.pub:ro
      - ./tls/sites/ycb-simple.pub:/keys/sites/ycb-simple.pub:ro
      - ./tls/sites/prism-clutter.pub:/keys/sites/prism-clutter.pub:ro
      - ./tls/sites/ycb-clutter.pub:/keys/sites/ycb-clutter.pub:ro
      - runs:/runs
    networks: [federation]
    restart: "no"
    tmpfs: ["/run/keys:mode=0700"]

  prism-simple:
    <<: *site
    command: [client, --scenario, prism-simple, --site-index, "0", --superlink, "server:9092", --data-dir, /data,
              --isolate, "no", --tls-ca, /run/keys/ca.crt, --site-key, /run/keys/sites/prism-simple.key]
    volumes:
      - ./tls/ca.crt:/keys/ca.crt:ro
      - ./tls/sites/prism-simple.key:/keys/sites/prism-simple.key:ro
      - data-prism-simple:/data

  ycb-simple:
    <<: *site
    command: [client, --scenario, ycb-simple, --site-index, "1", --superlink, "server:9092", --data-dir, /data, --ycb-root, /ycb,
              --isolate, "no", --tls-ca, /run/keys/ca.crt, --site-key, /run/keys/sites/ycb-simple.key]
    volumes:
      - ./tls/ca.crt:/keys/ca.crt:ro
      - ./tls/sites/ycb-simple.key:/keys/sites/ycb-simple.key:ro
      - data-ycb-simple:/data
      - ycb:/ycb:ro

  prism-clutter:
    <<: *site
    command: [client, --scenario, prism-clutter, --site-index, "2", --superlink, "server:9092", --data-dir, /data,
              --isolate, "no", --tls-ca, /run/keys/ca.crt, --site-key, /run/keys/sites/prism-clutter.key]
    volumes:
      - ./tls/ca.crt:/keys/ca.crt:ro
      - ./tls/sites/prism-clutter.key:/keys/sites/prism-clutter.key:ro
      - data-prism-clutter:/data

  ycb-clutter:
    <<: *site
    command: [client, --scenario, ycb-clutter, --site-index, "3", --superlink, "server:9092", --data-dir, /data, --ycb-root, /ycb,
              --isolate, "no", --tls-ca, /run/keys/ca.crt, --site-key, /run/keys/sites/ycb-clutter.key]
    volumes:
      - ./tls/ca.crt:/keys/ca.crt:ro
      - ./tls/sites/ycb-clutter.key:/keys/sites/ycb-clutter.key:ro
      - data-ycb-clutter:/data
      - ycb:/ycb:ro

networks:
  federation:
    internal: true  # no route out: the sites need none once their data and the YCB objects are in place

volumes:
  runs: {}
  data-prism-simple: {}
  data-ycb-simple: {}
  data-prism-clutter: {}
  data-ycb-clutter: {}
  ycb: {}
