"""The model registry: immutable, signed policy versions under M2R_HOME/models/<policy>/<version>/.

Nothing is imported here, so `m2r models --help` stays fast; use the modules:

    store      write_version(root, policy, networks, signer=, normalization=, metrics=, provenance=) → dir
               load_version(dir, trusted_keys) → ModelVersion (verified; .build(name) rebuilds a network)
               verify_version(dir, trusted_keys) → VerifiedFiles;  list_policies, list_versions
    aliases    resolve(root, policy, "latest" | "promoted" | "v0003"), promote, rollback
    signing    load_or_create_signer(M2R_HOME/keys), trusted_keys(M2R_HOME/keys)
    trust      Keyring: trusted keys read again (rate-limited) after a signature failure
    announce   build_announcement(dir, trusted_keys) → m2r.v1.ModelAnnouncement
    publish    serve_version, fetch_version, publish_announcement (Zenoh)
    alias_wire m2r.v1.AliasChange: publish_alias_change, AliasServer, query_alias (Zenoh)
    errors     RegistryError > IntegrityError, SignatureError, FetchError
    cli        `m2r models ls | show V | promote V | rollback | verify V | key`
"""
