# One image for every T2H service; the container's command picks the service (`t2h <service>`).
FROM python:3.12-slim
# libgl/libglib: OpenCV's V4L2 capture for a real DIGIT; nothing else is needed at run time.
RUN apt-get update && apt-get install -y --no-install-recommends libglib2.0-0 v4l-utils \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/t2h
COPY pyproject.toml README.md LICENSE ./
COPY t2h ./t2h
COPY schemas ./schemas
COPY services ./services
COPY bench ./bench
# franky-control only where a Franka is driven: build with --build-arg EXTRAS=franky
ARG EXTRAS=""
RUN pip install --no-cache-dir ".${EXTRAS:+[$EXTRAS]}"
COPY deploy/t2h.toml /etc/t2h/t2h.toml
ENV T2H_CONFIG=/etc/t2h/t2h.toml PYTHONUNBUFFERED=1
ENTRYPOINT ["t2h"]
CMD ["--help"]
