# openapi-python-client configuration for openapi.json (see docs/clients.md, "Generated clients").
# The generator knows JSON and application/octet-stream only; these lines make it treat the
# other media types of the spec as one of those. Each of them has a string/binary schema in
# the spec, so the generated code reads and sends them as bytes (a types.File):
content_type_overrides:
  # GET .../render.png answers a File (bytes) instead of None
  image/png: application/octet-stream
  # POST /v1/fields:estimate takes a File body, which the generated code sends as
  # text/plain (the last file type listed): pass format=csv for a CSV file
  text/csv: application/octet-stream
  text/plain: application/octet-stream
  # POST .../plan.geojson answers a typed PlanFeatureOut
  application/geo+json: application/json
  # GET /v1/fields/{id}/grids.npz answers a File (bytes)
  application/x-npz: application/octet-stream
  # GET .../speed_mask.zip answers a File (bytes)
  application/zip: application/octet-stream
