# The emloc image: emloc, emloc-rx and emloc-filterd on a slim Debian.
# Used by docker-compose.yml. Not built in the development environment
# (no Docker engine there); tests/compose.rs checks that the compose file
# names binaries and flags that exist.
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
