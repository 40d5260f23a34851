FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# torch 2.13.0 first, so no other package can pull another torch. Point TORCH_INDEX_URL at a
# CPU-only wheel index to get the CPU build; without it pip takes PyPI's wheel.
ARG TORCH_INDEX_URL=
RUN pip install ${TORCH_INDEX_URL:+--index-url $TORCH_INDEX_URL} torch==2.13.0
WORKDIR /app
COPY pyproject.toml README.md fastadapt.py ./
# Only the serving part: the core, the service, its migrations and the client library. The research
# code and the simulator stay out of the image (they are the `research` extra).
COPY models models
COPY service service
COPY migrations migrations
COPY clients clients
RUN pip install . && useradd --create-home --uid 10001 fastadapt && mkdir /data && chown fastadapt /data
USER fastadapt
ENV FASTADAPT_HOST=0.0.0.0 FASTADAPT_PORT=8000 FASTADAPT_DATABASE_URL=sqlite:////data/fastadapt.db
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s --start-period=20s \
  CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz').status != 200)"
CMD ["fastadapt", "serve"]
