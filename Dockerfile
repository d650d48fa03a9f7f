# One image for every role: `locus serve` (the default), `locus locate`, `locus auth ...`.
#   docker build -t locus .
#   docker run --rm -p 8000:8000 -e LOCUS_DATABASE_URL=postgresql://... locus
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY app app
COPY static static
COPY migrations migrations
# Wheels of Locus and of everything it needs; the final image installs them without a compiler.
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
RUN useradd --system --uid 10001 --create-home --home-dir /var/lib/locus locus
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-index --find-links /wheels locus && rm -rf /wheels
USER locus
WORKDIR /var/lib/locus
ENV LOCUS_HOST=0.0.0.0 LOCUS_PORT=8000 PYTHONUNBUFFERED=1
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
  CMD python -c "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/api/v1/ready', timeout=4).status != 200)"
ENTRYPOINT ["locus"]
CMD ["serve"]
