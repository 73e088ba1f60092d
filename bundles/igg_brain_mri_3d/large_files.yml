# The trained weights of the quick 3D configuration are stored in this bundle's models/ folder; they have
# no download location, so url is empty. The model zoo's download step (download_url) keeps a file that
# exists and matches hash_val, and would fail for a listed file that is missing.
# Update hash_val after replacing a file: python tools/update_bundle_release.py bundles/igg_brain_mri_3d
large_files:
  - path: "models/model_autoencoder.pt"
    url: ""
    hash_val: "7cdd632606af0b0f6d710187b7a8ad33"
    hash_type: "md5"
  - path: "models/model.pt"
    url: ""
    hash_val: "6e8c69d2438a78f31858821a45f0f454"
    hash_type: "md5"
