# The trained weights of the quick 2D configuration are stored in this bundle's models/ folder; they have
# no download location, so url is empty. The model zoo's download step (download_url) keeps a file that
# exists and matches hash_val, and would fail for a listed file that is missing.
# Update hash_val after replacing a file: python tools/update_bundle_release.py bundles/igg_brain_mri
large_files:
  - path: "models/model_autoencoder.pt"
    url: ""
    hash_val: "e4568b43dc4685625517e01d40e4ac56"
    hash_type: "md5"
  - path: "models/model.pt"
    url: ""
    hash_val: "767f569ca2cc3bdac1bc766d8d114baa"
    hash_type: "md5"
