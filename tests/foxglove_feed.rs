//! The Foxglove live feed of the telemetry service, read by a WebSocket client speaking the
//! Foxglove protocol (`foxglove.sdk.v1`): a stand-in fleet of three drones publishes real
//! telemetry samples over Zenoh and one of them a camera thumbnail made by the controller's
//! own encoder; the client subscribes to every channel advertised and receives every
//! drone's `foxglove.PoseInFrame` (on its route), the routes' `SceneUpdate` (the legs as a
//! line, the waypoints as spheres), the cross-track number series and the thumbnail as a
//! `foxglove.CompressedImage`.

mod fleet_common;

use fleet_common::*;
use foxglove::messages::{CompressedImage, PoseInFrame, SceneUpdate};
use foxglove::ws_protocol::client::{Subscribe, Subscription};
use foxglove::ws_protocol::server::ServerMessage;
use foxglove::ws_protocol::JsonMessage;
use foxglove::Decode;
use futures_util::{SinkExt, StreamExt};
use skylane_e2e::bin;
use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;
use std::time::Duration;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;
use zenoh::Wait;

const DRONES: [&str; 3] = ["fx-1", "fx-2", "fx-3"];

#[test]
fn foxglove_clients_receive_every_drones_pose_the_routes_and_the_camera() {
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "fx");
    let route = skylane_core::Route::resolve("fx", &routes).expect("route");
    let ep = free_endpoint();
    let fox = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        l.local_addr().expect("addr")
    };
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args(["serve", "--listen", &ep, "--http", "off", "--foxglove"])
        .arg(fox.to_string())
        .arg("--routes-dir")
        .arg(&routes)
        .env("SKYLANE_LOG", "warn");
    let _tel = Proc::start(c, false);
    // The stand-in fleet: 20 samples a second per drone for 20 s.
    let mut sim = Command::new(bin("skylane-telemetry"));
    sim.args([
        "simulate",
        "--route",
        "fx",
        "--rate-hz",
        "20",
        "--end-seq",
        "400",
    ])
    .args(DRONES.iter().flat_map(|d| ["--id", d]))
    .args([
        "--wait-subscriber-ms",
        "10000",
        "--connect",
        &ep,
        "--routes-dir",
    ])
    .arg(&routes);
    let _sim = Proc::start(sim, true);
    // A thumbnail of fx-1, as its controller makes and sends one.
    let rgb: Vec<u8> = (0..128 * 72 * 3).map(|i| (i % 199) as u8).collect();
    let jpeg = skylane_controller::thumbnail::encode(&rgb, 128, 72, 96).expect("jpeg");
    let session = zenoh::open(
        skylane_zenoh::ZenohSettings::connecting_to(std::slice::from_ref(&ep))
            .build()
            .expect("config"),
    )
    .wait()
    .expect("zenoh");
    let thumb_pub = session
        .declare_publisher(skylane_core::keys::thumbnail("fx-1"))
        .wait()
        .expect("publisher");

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let got = rt.block_on(async {
        let mut req = format!("ws://{fox}").into_client_request().expect("request");
        req.headers_mut().insert(
            "sec-websocket-protocol",
            "foxglove.sdk.v1".parse().expect("header"),
        );
        // The service may still be starting.
        let mut ws = None;
        for _ in 0..100 {
            match tokio_tungstenite::connect_async(req.clone()).await {
                Ok((s, _)) => {
                    ws = Some(s);
                    break;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
        let mut ws = ws.expect("connect to the Foxglove feed");
        let mut topics: BTreeMap<u32, String> = BTreeMap::new();
        let mut next_sub = 1u32;
        let mut poses: BTreeMap<String, PoseInFrame> = BTreeMap::new();
        let mut scene: Option<SceneUpdate> = None;
        let mut image: Option<CompressedImage> = None;
        let mut cross: BTreeSet<String> = BTreeSet::new();
        let deadline = tokio::time::Instant::now() + Duration::from_secs(40);
        let mut last_thumb: Option<std::time::Instant> = None;
        while poses.len() < DRONES.len() || scene.is_none() || image.is_none() || cross.is_empty() {
            // Thumbnails come a few times a second here (about once a second from a drone).
            if last_thumb.is_none_or(|t| t.elapsed() > Duration::from_millis(200)) {
                thumb_pub.put(jpeg.clone()).await.expect("thumbnail put");
                last_thumb = Some(std::time::Instant::now());
            }
            let m = tokio::time::timeout_at(deadline, ws.next())
                .await
                .unwrap_or_else(|_| {
                    panic!(
                        "not everything within 40 s: poses {:?}, scene {}, image {}, cross-track {cross:?}; topics {topics:?}",
                        poses.keys().collect::<Vec<_>>(),
                        scene.is_some(),
                        image.is_some()
                    )
                })
                .expect("feed closed")
                .expect("feed message");
            match m {
                Message::Text(t) => {
                    if let Ok(ServerMessage::Advertise(a)) = ServerMessage::parse_json(t.as_str()) {
                        let mut subs = Vec::new();
                        for ch in a.channels {
                            topics.insert(next_sub, ch.topic.to_string());
                            subs.push(Subscription::new(next_sub, ch.id));
                            next_sub += 1;
                        }
                        ws.send(Message::text(Subscribe::new(subs).to_string()))
                            .await
                            .expect("subscribe");
                    }
                }
                Message::Binary(b) => {
                    let Ok(ServerMessage::MessageData(d)) = ServerMessage::parse_binary(&b) else {
                        continue;
                    };
                    let topic = topics.get(&d.subscription_id).cloned().unwrap_or_default();
                    let data: &[u8] = &d.data;
                    if let Some(id) = topic.strip_prefix("/drone/").and_then(|r| r.strip_suffix("/pose")) {
                        poses.insert(id.to_string(), PoseInFrame::decode(data).expect("pose"));
                    } else if topic == "/routes" {
                        scene = Some(SceneUpdate::decode(data).expect("scene"));
                    } else if topic == "/drone/fx-1/camera" {
                        image = Some(CompressedImage::decode(data).expect("image"));
                    } else if topic.ends_with("/cross_track") {
                        let v: serde_json::Value = serde_json::from_slice(data).expect("json");
                        if v["cross_track_m"].is_number() {
                            cross.insert(v["drone_id"].as_str().unwrap_or_default().to_string());
                        }
                    }
                }
                _ => {}
            }
        }
        (poses, scene, image, cross)
    });
    let (poses, scene, image, cross) = got;
    assert_eq!(poses.keys().map(String::as_str).collect::<Vec<_>>(), DRONES);
    for (id, p) in &poses {
        assert_eq!(p.frame_id, "world", "{id}");
        let pos = p.pose.as_ref().and_then(|q| q.position).expect("position");
        let off = skylane_core::metrics::nearest_leg_distance(
            &route.waypoints,
            &nalgebra::Point2::new(pos.x, pos.y),
        );
        // The stand-in weaves at most WEAVE_AMPLITUDE_M off the route.
        assert!(
            off <= skylane_telemetry::simulate::WEAVE_AMPLITUDE_M + 1e-6,
            "{id} at {pos:?}: {off} m off the route"
        );
        assert!((pos.z - route.altitude_m).abs() < 1e-9);
    }
    let scene = scene.expect("scene");
    let e = scene
        .entities
        .iter()
        .find(|e| e.id == "route/fx")
        .expect("the route's entity");
    assert_eq!(e.lines[0].points.len(), route.waypoints.len());
    assert_eq!(e.spheres.len(), route.waypoints.len());
    let image = image.expect("image");
    assert_eq!(image.format, "jpeg");
    assert_eq!(&image.data[..], &jpeg[..]);
    assert!(!cross.is_empty());
    let _ = session.close().wait();
}
