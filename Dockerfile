# The emloc image: emloc, emloc-rx and emloc-filterd on a slim Debian, the
# image docker-compose.yml builds and the one to publish. It needs an image
# registry (rust:1-bookworm, debian:bookworm-slim); where none is reachable
# (the CI and development machines), Dockerfile.host makes the same image
# from binaries built on the host, and that is what tests/compose.rs runs.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bins

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --no-create-home emloc
COPY --from=build /src/target/release/emloc /src/target/release/emloc-rx /src/target/release/emloc-filterd /usr/local/bin/
COPY config /etc/emloc
USER emloc
ENV RUST_LOG=info
# every service of docker-compose.yml gives its own command
CMD ["emloc", "--help"]
