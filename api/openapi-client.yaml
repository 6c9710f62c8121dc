# openapi-python-client's configuration for a client of api/openapi.json:
#   openapi-python-client generate --path api/openapi.json --config api/openapi-client.yaml
# The generator reads JSON, application/octet-stream and text/* only; these media types of the API are
# bytes to it (the generated code still sends and expects the original Content-Type).
content_type_overrides:
  text/plain: application/octet-stream
  text/csv: application/octet-stream
  application/zip: application/octet-stream
