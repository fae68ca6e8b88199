//! Routes: the waypoints a drone must fly, the world they lie in, and the flight's height
//! and speed. Loaded from TOML (`fleet-config/routes/*.toml`) and validated.
//!
//! ```toml
//! name = "blocks-1"
//! world = { kind = "blocks", seed = 1 }      # kind: "blocks" | "landscape"
//! altitude_m = 5.0                           # optional, default 5.0
//! speed_mps = 1.0                            # optional, default 1.0
//! waypoints = [[0.0, 0.0], [0.0, 25.0], [18.0, 25.0]]   # [x, y] metres, world frame
//! ```
//! Unknown keys are an error, so a typo is never silently ignored.

use crate::error::RouteError;
use crate::metrics::{route_length, sum_of_angle_change};
use crate::params;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Two consecutive waypoints closer than this (metres) are "identical".
pub const MIN_LEG_LENGTH_M: f64 = 1e-3;

/// The kind of simulated world a route lies in (the paper's two Unreal scenes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WorldKind {
    /// Abstract coloured boxes on a flat floor.
    Blocks,
    /// Terrain with mountains, frozen lakes, trees and snow.
    Landscape,
}

impl std::fmt::Display for WorldKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            WorldKind::Blocks => "blocks",
            WorldKind::Landscape => "landscape",
        })
    }
}

/// Which world, and the seed that generates it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldSpec {
    /// The kind of world.
    pub kind: WorldKind,
    /// The generator's seed: the same seed gives the same world on every machine.
    pub seed: u64,
}

/// The on-disk form, exactly the schema above. Waypoints are read as lists of any length
/// and checked to hold exactly two numbers (a fixed `[f64; 2]` would silently drop a third).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RouteFile {
    name: String,
    world: WorldSpec,
    #[serde(default = "default_altitude")]
    altitude_m: f64,
    #[serde(default = "default_speed")]
    speed_mps: f64,
    waypoints: Vec<Vec<f64>>,
}

fn default_altitude() -> f64 {
    params::ALTITUDE_M
}
fn default_speed() -> f64 {
    params::SPEED_MPS
}

/// A validated route.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    /// Short identifier, `[a-z0-9_-]+`; also used in Zenoh keys and file names.
    pub name: String,
    /// The world the route lies in.
    pub world: WorldSpec,
    /// Flight height, metres.
    pub altitude_m: f64,
    /// Forward speed, metres per second.
    pub speed_mps: f64,
    /// Waypoints in the world frame, metres; at least two.
    pub waypoints: Vec<Point2<f64>>,
}

const INLINE: &str = "<inline>";

/// Whether `s` can name a route: non-empty, only `a-z`, `0-9`, `-` and `_` (it is also a
/// file name and a Zenoh key chunk).
pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
}

impl Route {
    /// Builds and validates a route in code.
    pub fn new(
        name: impl Into<String>,
        world: WorldSpec,
        waypoints: Vec<Point2<f64>>,
    ) -> Result<Self, RouteError> {
        let r = Route {
            name: name.into(),
            world,
            altitude_m: params::ALTITUDE_M,
            speed_mps: params::SPEED_MPS,
            waypoints,
        };
        r.validate(Path::new(INLINE))?;
        Ok(r)
    }

    /// Loads and validates a route file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, RouteError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| RouteError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates route TOML; `path` is only used in error messages.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, RouteError> {
        let file: RouteFile = toml::from_str(text).map_err(|e| RouteError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        })?;
        let mut waypoints = Vec::with_capacity(file.waypoints.len());
        for (i, w) in file.waypoints.iter().enumerate() {
            match w.as_slice() {
                [x, y] => waypoints.push(Point2::new(*x, *y)),
                other => {
                    return Err(RouteError::Invalid {
                        path: path.to_path_buf(),
                        field: format!("waypoints[{i}]"),
                        reason: format!(
                            "has {} number(s) {other:?}; a waypoint is [x, y]: east and north \
                             in metres (the height is the route's `altitude_m`)",
                            other.len()
                        ),
                    })
                }
            }
        }
        let route = Route {
            name: file.name,
            world: file.world,
            altitude_m: file.altitude_m,
            speed_mps: file.speed_mps,
            waypoints,
        };
        route.validate(path)?;
        Ok(route)
    }

    /// The route named `name` in `routes_dir` (its file `<routes_dir>/<name>.toml`) and
    /// nothing else: a name that is not a route name ([`valid_name`]: no path, no `..`, no
    /// extension) is refused without touching the file system, and the file must name the
    /// same route. For names that come from outside (a telemetry sample, a manifest): unlike
    /// [`Route::resolve`], it never opens a path it is given.
    pub fn by_name(name: &str, routes_dir: &Path) -> Result<Self, RouteError> {
        if !valid_name(name) {
            return Err(RouteError::BadName {
                name: name.chars().take(64).collect(),
            });
        }
        let path = routes_dir.join(format!("{name}.toml"));
        if !path.is_file() {
            return Err(RouteError::NotFound {
                name: name.to_string(),
                dir: routes_dir.to_path_buf(),
            });
        }
        let r = Self::load(&path)?;
        if r.name != name {
            return Err(RouteError::Invalid {
                path,
                field: "name".into(),
                reason: format!("the file names route `{}`, not `{name}`", r.name),
            });
        }
        Ok(r)
    }

    /// Finds a route by name under `routes_dir`, or loads `name_or_path` when it is a file.
    /// For names and paths the user types; see [`Route::by_name`] for names from outside.
    pub fn resolve(name_or_path: &str, routes_dir: &Path) -> Result<Self, RouteError> {
        let p = Path::new(name_or_path);
        if p.is_file() {
            return Self::load(p);
        }
        let looks_like_path = name_or_path.ends_with(".toml") || name_or_path.contains('/');
        let candidate = routes_dir.join(format!("{name_or_path}.toml"));
        if !looks_like_path && candidate.is_file() {
            return Self::load(candidate);
        }
        if looks_like_path {
            // Let the read error say exactly what is wrong with the path.
            return Self::load(p);
        }
        Err(RouteError::NotFound {
            name: name_or_path.to_string(),
            dir: routes_dir.to_path_buf(),
        })
    }

    /// The route as TOML in the file schema (what datasets embed in their metadata).
    pub fn to_toml(&self) -> String {
        let file = RouteFile {
            name: self.name.clone(),
            world: self.world,
            altitude_m: self.altitude_m,
            speed_mps: self.speed_mps,
            waypoints: self.waypoints.iter().map(|p| vec![p.x, p.y]).collect(),
        };
        toml::to_string(&file).unwrap_or_default()
    }

    /// Sum of the Euclidean lengths of the legs, metres.
    pub fn length_m(&self) -> f64 {
        route_length(&self.waypoints)
    }

    /// Sum of Angle Change of the route, radians (paper 3.4).
    pub fn sac_rad(&self) -> f64 {
        sum_of_angle_change(&self.waypoints)
    }

    /// Time the route takes at its speed along the legs, seconds.
    pub fn nominal_time_s(&self) -> f64 {
        self.length_m() / self.speed_mps
    }

    /// The smallest axis-aligned box holding all waypoints: (min, max).
    pub fn bounds(&self) -> (Point2<f64>, Point2<f64>) {
        let mut lo = Point2::new(f64::INFINITY, f64::INFINITY);
        let mut hi = Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
        for w in &self.waypoints {
            lo.x = lo.x.min(w.x);
            lo.y = lo.y.min(w.y);
            hi.x = hi.x.max(w.x);
            hi.y = hi.y.max(w.y);
        }
        (lo, hi)
    }

    /// The outline of the world the simulator generates for this route: its waypoints'
    /// bounding box grown by the world kind's margin
    /// ([`params::BLOCKS_WORLD_MARGIN_M`], [`params::LANDSCAPE_WORLD_MARGIN_M`]): (min, max).
    pub fn world_bounds(&self) -> (Point2<f64>, Point2<f64>) {
        let m = match self.world.kind {
            WorldKind::Blocks => params::BLOCKS_WORLD_MARGIN_M,
            WorldKind::Landscape => params::LANDSCAPE_WORLD_MARGIN_M,
        };
        let (lo, hi) = self.bounds();
        (
            Point2::new(lo.x - m, lo.y - m),
            Point2::new(hi.x + m, hi.y + m),
        )
    }

    fn validate(&self, path: &Path) -> Result<(), RouteError> {
        let bad = |field: String, reason: String| RouteError::Invalid {
            path: path.to_path_buf(),
            field,
            reason,
        };
        if !valid_name(&self.name) {
            return Err(bad(
                "name".into(),
                format!(
                    "`{}` must be non-empty and use only a-z, 0-9, `-` and `_`",
                    self.name
                ),
            ));
        }
        if !(self.altitude_m.is_finite() && self.altitude_m > 0.0) {
            return Err(bad(
                "altitude_m".into(),
                format!(
                    "must be a positive number of metres, got {}",
                    self.altitude_m
                ),
            ));
        }
        if !(self.speed_mps.is_finite() && self.speed_mps > 0.0) {
            return Err(bad(
                "speed_mps".into(),
                format!("must be a positive number of m/s, got {}", self.speed_mps),
            ));
        }
        if self.waypoints.len() < 2 {
            return Err(bad(
                "waypoints".into(),
                format!("needs at least 2 waypoints, got {}", self.waypoints.len()),
            ));
        }
        for (i, w) in self.waypoints.iter().enumerate() {
            if !(w.x.is_finite() && w.y.is_finite()) {
                return Err(bad(
                    format!("waypoints[{i}]"),
                    format!("coordinates must be finite, got [{}, {}]", w.x, w.y),
                ));
            }
        }
        for (i, pair) in self.waypoints.windows(2).enumerate() {
            if (pair[1] - pair[0]).norm() < MIN_LEG_LENGTH_M {
                return Err(bad(
                    format!("waypoints[{}]", i + 1),
                    format!(
                        "is the same point as waypoints[{i}] ([{}, {}]); consecutive waypoints must differ",
                        pair[1].x, pair[1].y
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// The routes folder: `$SKYLANE_ROUTES_DIR`, else `fleet-config/routes` in the current
/// directory or any parent, else the one in the source tree this binary was built from.
pub fn default_routes_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("SKYLANE_ROUTES_DIR") {
        return PathBuf::from(d);
    }
    if let Ok(cwd) = std::env::current_dir() {
        for dir in cwd.ancestors() {
            let c = dir.join("fleet-config").join("routes");
            if c.is_dir() {
                return c;
            }
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fleet-config/routes")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Route, RouteError> {
        Route::from_toml_str(s, Path::new("test.toml"))
    }

    const GOOD: &str = r#"
name = "r1"
world = { kind = "blocks", seed = 1 }
waypoints = [[0.0, 0.0], [0.0, 25.0], [18.0, 25.0]]
"#;

    fn err_of(s: &str) -> String {
        match parse(s) {
            Ok(_) => panic!("accepted a bad route:\n{s}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn good_route_has_defaults() {
        let r = parse(GOOD).expect("valid");
        assert_eq!(r.altitude_m, 5.0);
        assert_eq!(r.speed_mps, 1.0);
        assert_eq!(r.waypoints.len(), 3);
        assert!((r.length_m() - 43.0).abs() < 1e-12);
        assert!((r.sac_rad() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let again = parse(&r.to_toml()).expect("round trip");
        assert_eq!(again, r);
    }

    #[test]
    fn a_waypoint_with_three_numbers_is_refused_by_index() {
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1 }\n\
             waypoints = [[0.0, 0.0], [0.0, 10.0, 1.0], [5.0, 10.0]]\n",
        );
        assert!(
            e.contains("test.toml") && e.contains("waypoints[1]") && e.contains("[x, y]"),
            "{e}"
        );
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0], [1.0, 1.0]]\n",
        );
        assert!(e.contains("waypoints[0]") && e.contains("1 number"), "{e}");
    }

    #[test]
    fn missing_key() {
        let e = err_of("name = \"r\"\nwaypoints = [[0.0,0.0],[1.0,1.0]]\n");
        assert!(e.contains("test.toml") && e.contains("world"), "{e}");
    }

    #[test]
    fn unknown_key() {
        let e = err_of(&format!("{GOOD}\nspeeed_mps = 2.0\n"));
        assert!(e.contains("speeed_mps"), "{e}");
    }

    #[test]
    fn unknown_key_in_world() {
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1, sed = 2 }\nwaypoints = [[0.0,0.0],[1.0,1.0]]\n",
        );
        assert!(e.contains("sed"), "{e}");
    }

    #[test]
    fn too_few_waypoints() {
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0,0.0]]\n",
        );
        assert!(e.contains("`waypoints`") && e.contains("at least 2"), "{e}");
    }

    #[test]
    fn non_finite_coordinate() {
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0,0.0],[nan,1.0]]\n",
        );
        assert!(e.contains("waypoints[1]") && e.contains("finite"), "{e}");
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0,0.0],[1.0,inf]]\n",
        );
        assert!(e.contains("waypoints[1]"), "{e}");
    }

    #[test]
    fn identical_consecutive() {
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0,0.0],[3.0,1.0],[3.0,1.0]]\n",
        );
        assert!(
            e.contains("waypoints[2]") && e.contains("waypoints[1]"),
            "{e}"
        );
    }

    #[test]
    fn unknown_world_kind() {
        let e = err_of(
            "name = \"r\"\nworld = { kind = \"desert\", seed = 1 }\nwaypoints = [[0.0,0.0],[1.0,1.0]]\n",
        );
        assert!(e.contains("desert") && e.contains("blocks"), "{e}");
    }

    #[test]
    fn non_positive_altitude_and_speed() {
        let e = err_of(&format!("altitude_m = 0.0\n{GOOD}"));
        assert!(e.contains("altitude_m"), "{e}");
        let e = err_of(&format!("altitude_m = -3.0\n{GOOD}"));
        assert!(e.contains("altitude_m"), "{e}");
        let e = err_of(&format!("speed_mps = 0.0\n{GOOD}"));
        assert!(e.contains("speed_mps"), "{e}");
    }

    #[test]
    fn not_toml() {
        let e = err_of("this is { not toml");
        assert!(e.contains("test.toml"), "{e}");
    }

    #[test]
    fn bad_name() {
        let e = err_of(&GOOD.replace("\"r1\"", "\"Route 1\""));
        assert!(e.contains("`name`"), "{e}");
    }

    #[test]
    fn missing_file() {
        let e = Route::load("/definitely/not/here.toml")
            .expect_err("no file")
            .to_string();
        assert!(e.contains("/definitely/not/here.toml"), "{e}");
        let dir = tempfile::tempdir().expect("tmp");
        let e = Route::resolve("nope", dir.path())
            .expect_err("no route")
            .to_string();
        assert!(e.contains("nope"), "{e}");
    }

    #[test]
    fn by_name_opens_only_route_names_of_the_folder() {
        let tmp = tempfile::tempdir().expect("tmp");
        let dir = tmp.path().join("routes");
        std::fs::create_dir_all(&dir).expect("mkdir");
        let text = "name = \"r1\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0,0.0],[1.0,1.0]]\n";
        std::fs::write(dir.join("r1.toml"), text).expect("write");
        std::fs::write(dir.join("alias.toml"), text).expect("write");
        std::fs::write(tmp.path().join("outside.toml"), text).expect("write");
        assert_eq!(Route::by_name("r1", &dir).expect("r1").name, "r1");
        for bad in ["../outside", "/etc/passwd", "r1.toml", "", "R1", "a b"] {
            assert!(
                matches!(Route::by_name(bad, &dir), Err(RouteError::BadName { .. })),
                "{bad:?} refused"
            );
        }
        assert!(matches!(
            Route::by_name("nope", &dir),
            Err(RouteError::NotFound { .. })
        ));
        // A file under another name than the route it holds.
        assert!(matches!(
            Route::by_name("alias", &dir),
            Err(RouteError::Invalid { .. })
        ));
        // resolve, for what users type, still takes paths.
        assert!(
            Route::resolve(&tmp.path().join("outside.toml").display().to_string(), &dir).is_ok()
        );
    }
}
