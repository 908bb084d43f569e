# openapi-python-client's config for pairlab's OpenAPI document (docs/api.md; the test
# tests/it/api_client.rs generates with it). The package is `pairlab_client`. No post hooks
# (the generator would otherwise run ruff over the code it wrote). The generator handles only
# JSON, text/* and application/octet-stream bodies: the document's other media types, which say
# what the server really sends, are read as the text or bytes they are.
package_name_override: pairlab_client
project_name_override: pairlab-client
post_hooks: []
content_type_overrides:
  video/mp4: application/octet-stream
  image/png: application/octet-stream
  application/vnd.apache.parquet: application/octet-stream
  application/x-ndjson: text/plain
