# The trained weights of the quick plant configuration are stored in this bundle's models/ folder; they have
# no download location, so url is empty. The model zoo's download step (download_url) keeps a file that
# exists and matches hash_val, and would fail for a listed file that is missing.
# Update hash_val after replacing a file: python tools/update_bundle_release.py bundles/igg_plant
large_files:
  - path: "models/model_autoencoder.pt"
    url: ""
    hash_val: "c0ef952b7ec33b836c3068071cf691d1"
    hash_type: "md5"
  - path: "models/model.pt"
    url: ""
    hash_val: "f9513e6bc1bfed4ffc3bc8bbd8e9557e"
    hash_type: "md5"
