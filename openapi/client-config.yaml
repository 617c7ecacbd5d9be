content_type_overrides:
  image/png: application/octet-stream
  text/csv: application/octet-stream
  text/plain: application/octet-stream
  application/geo+json: application/json
  application/x-npz: application/octet-stream
