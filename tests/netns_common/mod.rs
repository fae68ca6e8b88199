//! Linux network namespaces for the tests of a fleet across machines: a ground namespace
//! with a bridge at [`GROUND_IP`] and one namespace per member on a veth link to it
//! (10.99.0.2, .3, ...). Needs root and iproute2; [`cannot_run`] says why not.
#![allow(dead_code)]

use std::process::Command;

/// The ground's address on the bridge.
pub const GROUND_IP: &str = "10.99.0.1";

/// Runs `ip ARGS`; the error is its stderr.
pub fn ip(args: &[&str]) -> Result<(), String> {
    let o = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if o.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

/// The test's namespaces and links; deleted when dropped (processes first: drop them
/// before).
pub struct Net {
    tag: String,
    names: Vec<String>,
}

impl Net {
    pub fn ns(&self, role: &str) -> String {
        format!("{}-{role}", self.tag)
    }

    /// Ground with a bridge at [`GROUND_IP`]; one namespace per member, each on a veth
    /// link to the bridge at 10.99.0.<2..>.
    pub fn build(members: &[&str]) -> Result<Self, String> {
        let tag = format!("sk{}", std::process::id() % 100_000);
        let mut net = Self {
            tag: tag.clone(),
            names: Vec::new(),
        };
        let ground = net.ns("ground");
        ip(&["netns", "add", &ground])?;
        net.names.push(ground.clone());
        ip(&["-n", &ground, "link", "set", "lo", "up"])?;
        ip(&["-n", &ground, "link", "add", "br0", "type", "bridge"])?;
        ip(&[
            "-n",
            &ground,
            "addr",
            "add",
            &format!("{GROUND_IP}/24"),
            "dev",
            "br0",
        ])?;
        ip(&["-n", &ground, "link", "set", "br0", "up"])?;
        for (i, m) in members.iter().enumerate() {
            let ns = net.ns(m);
            ip(&["netns", "add", &ns])?;
            net.names.push(ns.clone());
            let (a, b) = (format!("{tag}{i}a"), format!("{tag}{i}b"));
            ip(&["link", "add", &a, "type", "veth", "peer", "name", &b])?;
            ip(&["link", "set", &a, "netns", &ns])?;
            ip(&["link", "set", &b, "netns", &ground])?;
            ip(&["-n", &ground, "link", "set", &b, "master", "br0"])?;
            ip(&["-n", &ground, "link", "set", &b, "up"])?;
            ip(&["-n", &ns, "link", "set", "lo", "up"])?;
            ip(&[
                "-n",
                &ns,
                "addr",
                "add",
                &format!("10.99.0.{}/24", i + 2),
                "dev",
                &a,
            ])?;
            ip(&["-n", &ns, "link", "set", &a, "up"])?;
        }
        Ok(net)
    }

    /// The link of member number `i` (in its namespace), down or up.
    pub fn link(&self, member: &str, i: usize, up: bool) {
        ip(&[
            "-n",
            &self.ns(member),
            "link",
            "set",
            &format!("{}{i}a", self.tag),
            if up { "up" } else { "down" },
        ])
        .expect("link");
    }

    /// `cmd` run inside namespace `role` (same program, arguments and environment).
    pub fn exec(&self, role: &str, cmd: &Command) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.ns(role)])
            .arg(cmd.get_program())
            .args(cmd.get_args());
        for (k, v) in cmd.get_envs() {
            match v {
                Some(v) => c.env(k, v),
                None => c.env_remove(k),
            };
        }
        if let Some(d) = cmd.get_current_dir() {
            c.current_dir(d);
        }
        c
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for n in self.names.iter().rev() {
            let _ = ip(&["netns", "del", n]);
        }
    }
}

/// Why this machine cannot run the test, if it cannot.
pub fn cannot_run() -> Option<String> {
    let probe = format!("skprobe{}", std::process::id() % 100_000);
    match ip(&["netns", "add", &probe]) {
        Ok(()) => {
            let _ = ip(&["netns", "del", &probe]);
            None
        }
        Err(e) => Some(format!(
            "cannot make a network namespace ({e}): it needs root and iproute2"
        )),
    }
}
