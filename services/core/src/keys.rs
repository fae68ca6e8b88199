//! The names of every channel between skylane's processes, in one place: Zenoh key
//! expressions (between machines) and iceoryx2 service names (between processes on one
//! drone). Payload types are in [`crate::wire`]; `docs/wire.md` lists each with its version.

/// Root of every skylane Zenoh key.
pub const ROOT: &str = "skylane";

/// Telemetry samples of one drone: `skylane/telemetry/<drone_id>` ([`crate::wire::TelemetrySample`], JSON).
pub fn telemetry(drone_id: &str) -> String {
    format!("{ROOT}/telemetry/{drone_id}")
}
/// Every drone's telemetry.
pub const TELEMETRY_ALL: &str = "skylane/telemetry/*";

/// Resend requests of the telemetry service to one drone, for telemetry samples the
/// ground is missing: `skylane/resend/telemetry/<drone_id>` ([`crate::wire::ResendRequest`],
/// JSON). The drone puts what it still holds again on [`telemetry`].
pub fn telemetry_resend(drone_id: &str) -> String {
    format!("{ROOT}/resend/telemetry/{drone_id}")
}
/// Every drone's resend requests.
pub const TELEMETRY_RESEND_ALL: &str = "skylane/resend/telemetry/*";

/// A drone's question at the end of a flight, "what of this flight's telemetry do you
/// lack?": `skylane/receipt/telemetry/<drone_id>` (a query with a
/// [`crate::wire::ReceiptQuery`]; the telemetry service answers with a
/// [`crate::wire::ResendRequest`] that ends in the open range past the newest sample it has).
pub fn telemetry_receipt(drone_id: &str) -> String {
    format!("{ROOT}/receipt/telemetry/{drone_id}")
}
/// Every drone's receipt queries.
pub const TELEMETRY_RECEIPT_ALL: &str = "skylane/receipt/telemetry/*";

/// Camera thumbnails of one drone, a small JPEG at a low rate (the operator's dashboard):
/// `skylane/thumbnail/<drone_id>`.
pub fn thumbnail(drone_id: &str) -> String {
    format!("{ROOT}/thumbnail/{drone_id}")
}
/// Every drone's thumbnails.
pub const THUMBNAIL_ALL: &str = "skylane/thumbnail/*";

/// Liveliness token of one drone: `skylane/alive/drone/<drone_id>`.
pub fn drone_alive(drone_id: &str) -> String {
    format!("{ROOT}/alive/drone/{drone_id}")
}
/// Every drone's liveliness token.
pub const DRONE_ALIVE_ALL: &str = "skylane/alive/drone/*";

/// Signed manifest announcements and the queryable for the current manifest of a route:
/// `skylane/registry/manifest/<route>`.
pub fn manifest(route: &str) -> String {
    format!("{ROOT}/registry/manifest/{route}")
}
/// Every route's manifest.
pub const MANIFEST_ALL: &str = "skylane/registry/manifest/*";

/// Queryable serving artifact bytes by sha256 in chunks:
/// `skylane/registry/artifact/<sha256>/<chunk_index>`.
pub fn artifact_chunk(sha256: &str, chunk: u64) -> String {
    format!("{ROOT}/registry/artifact/{sha256}/{chunk}")
}

/// Every artifact chunk (the registry's queryable).
pub const ARTIFACT_ALL: &str = "skylane/registry/artifact/**";

/// Control queryable of the registry service: a query makes it rescan its store and
/// announce every route whose current version changed (`skylane registry publish` sends
/// one). Replies with the current manifests (JSON).
pub const REGISTRY_CONTROL: &str = "skylane/registry/control/reload";

/// Queryable of the telemetry service answering the fleet's aggregate report (JSON, see
/// the `skylane-telemetry` crate): `skylane/ground/telemetry/report`.
pub const TELEMETRY_REPORT: &str = "skylane/ground/telemetry/report";

/// Queryable of the telemetry service answering the live figures per route and model
/// version ([`crate::rollout::VersionFiguresReply`], JSON), what the registry's rollout
/// controller gates candidates on: `skylane/ground/telemetry/rollout`.
pub const TELEMETRY_ROLLOUT: &str = "skylane/ground/telemetry/rollout";

/// A route's rollout state, put by the registry on every change and answered to queries
/// ([`crate::rollout::RolloutState`], JSON): `skylane/registry/rollout/<route>`.
pub fn rollout(route: &str) -> String {
    format!("{ROOT}/registry/rollout/{route}")
}
/// Every route's rollout state.
pub const ROLLOUT_ALL: &str = "skylane/registry/rollout/*";

/// iceoryx2 service carrying camera frames from the controller to inference:
/// `skylane/<drone_id>/frames`.
pub fn frames_service(drone_id: &str) -> String {
    format!("{ROOT}/{drone_id}/frames")
}
/// iceoryx2 service carrying yaw commands from inference to the controller:
/// `skylane/<drone_id>/commands`.
pub fn commands_service(drone_id: &str) -> String {
    format!("{ROOT}/{drone_id}/commands")
}
