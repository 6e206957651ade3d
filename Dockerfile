# hilt: the training and serving service.
#
#   docker build -t hilt .
#   docker run -p 8080:8080 -v hilt-data:/data -e HILT_ADMIN_TOKEN=$(openssl rand -hex 32) hilt
#
# The data directory (SQLite database, generated admin token, state key) is the volume /data.
# With -e HILT_DATABASE_URL=postgres://… the data lives in PostgreSQL instead, and the same image
# runs `serve --workers 0` and any number of `worker` containers on it.

# ---- build ----
FROM rust:1-bookworm AS build
WORKDIR /src
# Dependencies first, in their own layer: it is rebuilt only when the manifests change.
COPY Cargo.toml Cargo.lock ./
COPY .cargo .cargo
RUN mkdir src && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
    && cargo build --release --locked \
    && rm -rf src
COPY src src
COPY api api
COPY migrations migrations
RUN touch src/main.rs src/lib.rs \
    && cargo build --release --locked --bin hilt \
    && cp target/release/hilt /usr/local/bin/hilt

# ---- run ----
FROM debian:bookworm-slim
RUN groupadd --system --gid 10001 hilt \
    && useradd --system --uid 10001 --gid hilt --home-dir /data --shell /usr/sbin/nologin hilt \
    && mkdir -p /data && chown hilt:hilt /data
COPY --from=build /usr/local/bin/hilt /usr/local/bin/hilt
USER hilt:hilt
ENV HILT_DATA_DIR=/data \
    HILT_ADDR=0.0.0.0:8080 \
    RAYON_NUM_THREADS=1 \
    RUST_LOG=info
VOLUME ["/data"]
EXPOSE 8080
ENTRYPOINT ["/usr/local/bin/hilt"]
CMD ["serve"]
