//! An authenticated bus with per-key rights (zenoh user/password authentication and
//! access control), kept in one directory that every host of a graph shares.
//!
//! The directory holds `passwords` (zenoh's `user:password` dictionary, one identity per
//! line, mode 0600) and `acl.json5` (zenoh's `access_control` section). On such a bus the
//! router is the one place that checks: it accepts a link only from a session that presents
//! a password from the dictionary, and every message an identity sends is checked when it
//! enters the router: a put, a queryable, a reply, a query or a liveliness token is
//! accepted only on the keys its [`Rights`] list; subscriptions are open to every identity.
//! Every other session is a client of the router (a peer would accept links from other
//! peers, and zenoh tells the side that opens a link nothing authenticated about the side
//! that accepts it), so no message reaches a node without passing the router's check.
//!
//! A rule admits a message only when one of its key expressions *includes* the message's
//! key, so a put on a wildcard (`react/**`) is refused unless the sender may publish on
//! everything it covers.
//!
//! How an identity proves itself follows the endpoints' scheme ([`Proof`]): on `tcp/…`,
//! by its password (the link is not encrypted, the router is not authenticated to the
//! client, and any holder of the dictionary can take any identity: one machine, or a
//! trusted network); on `tls/…`, by its own certificate (see [`crate::certs`]): encrypted,
//! both ends authenticated, each identity bound to a key only its host holds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::RuntimeError;

/// The dictionary file inside an access directory.
pub const PASSWORDS_FILE: &str = "passwords";
/// The access-control policy inside an access directory.
pub const POLICY_FILE: &str = "acl.json5";

/// What one identity may send. Key expressions use zenoh's syntax (`*`, `**`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Rights {
    /// Who (a node name, an operator, `router`).
    pub user: String,
    /// Keys it may put (and delete) on.
    pub publish: Vec<String>,
    /// Keys it may serve: declare a queryable and reply.
    pub serve: Vec<String>,
    /// Keys it may query (queries carry payloads that change state, e.g. `sim/control`).
    pub query: Vec<String>,
    /// Liveliness tokens it may declare.
    pub alive: Vec<String>,
}

const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

/// How the identities of an authenticated bus prove who they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Proof {
    /// zenoh's user/password authentication on `tcp/` links.
    Password,
    /// Mutual TLS on `tls/` links: the certificate's common name is the identity.
    Certificate,
}

impl Proof {
    /// The proof an authenticated bus on `endpoints` uses: every endpoint `tls/` for
    /// certificates, every one `tcp/` for passwords; a mix is refused (`field` names it).
    pub fn of_endpoints(field: &str, endpoints: &[String]) -> Result<Self, RuntimeError> {
        let tls = endpoints.iter().filter(|e| e.starts_with("tls/")).count();
        match (tls, endpoints.len()) {
            (0, _) => Ok(Self::Password),
            (t, n) if t == n => Ok(Self::Certificate),
            _ => Err(RuntimeError::config(
                field,
                format!("{endpoints:?}: an authenticated bus is all tls/ (certificates) or all tcp/ (passwords)"),
            )),
        }
    }
}

/// zenoh's `access_control` section for `identities` (the router's): deny by default;
/// every identity may subscribe to everything and receive everything; each sends only what
/// its rights list. An identity is matched by its user name or its certificate's common
/// name, as `proof` says.
pub fn access_control(identities: &[Rights], proof: Proof) -> Value {
    // `**` does not cover verbatim chunks: the liveliness space is named on its own.
    let everything = ["**".to_string(), react_messages::topics::alive_all(), react_messages::topics::graph_all()];
    let mut rules = vec![
        rule(
            "read",
            &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            &everything,
        ),
        rule("deliver", &ALL_MESSAGES, "egress", &everything),
    ];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for r in identities {
        let mut own = vec!["read".to_string(), "deliver".to_string()];
        for (what, messages, keys) in [
            ("publish", &["put", "delete"][..], &r.publish),
            ("serve", &["declare_queryable", "reply"][..], &r.serve),
            ("query", &["query"][..], &r.query),
            ("alive", &["liveliness_token"][..], &r.alive),
        ] {
            if !keys.is_empty() {
                let id = format!("{what}-{}", r.user);
                rules.push(rule(&id, messages, "ingress", keys));
                own.push(id);
            }
        }
        subjects.push(match proof {
            Proof::Password => json!({ "id": r.user, "usernames": [r.user] }),
            Proof::Certificate => json!({ "id": r.user, "cert_common_names": [r.user] }),
        });
        policies.push(json!({ "id": format!("policy-{}", r.user), "rules": own, "subjects": [r.user] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

fn rule(id: &str, messages: &[&str], flow: &str, keys: &[String]) -> Value {
    json!({ "id": id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys })
}

/// The identities of a dictionary file, with their passwords.
fn read_dictionary(path: &Path) -> Result<BTreeMap<String, String>, RuntimeError> {
    let field = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| RuntimeError::config(&field, format!("cannot read: {e}")))?;
    let mut users = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let (user, password) = line
            .split_once(':')
            .map(|(u, p)| (u.trim(), p.trim()))
            .filter(|(u, p)| !u.is_empty() && !p.is_empty())
            .ok_or_else(|| RuntimeError::config(format!("{field}:{}", i + 1), "expected user:password"))?;
        users.insert(user.to_string(), password.to_string());
    }
    Ok(users)
}

/// Makes sure `dir` holds a password for every identity in `users`, creating the directory
/// (0700) and the dictionary (0600) as needed and keeping every existing entry. Returns the
/// identities it added.
pub fn ensure_identities(dir: &Path, users: &[String]) -> Result<Vec<String>, RuntimeError> {
    create_private_dir(dir)?;
    let path = dir.join(PASSWORDS_FILE);
    let mut known = if path.exists() { read_dictionary(&path)? } else { BTreeMap::new() };
    let mut added = Vec::new();
    for user in users {
        check_user(user)?;
        if !known.contains_key(user) {
            known.insert(user.clone(), new_password());
            added.push(user.clone());
        }
    }
    if !added.is_empty() || !path.exists() {
        let text: String = known.iter().map(|(u, p)| format!("{u}:{p}\n")).collect();
        write_private(&path, &text)?;
    }
    Ok(added)
}

/// Writes the policy file of `dir` for `identities` (replaced atomically).
pub fn write_policy(dir: &Path, identities: &[Rights], proof: Proof) -> Result<PathBuf, RuntimeError> {
    create_private_dir(dir)?;
    let path = dir.join(POLICY_FILE);
    let text = serde_json::to_string_pretty(&access_control(identities, proof))
        .map_err(|e| RuntimeError::config("policy", e.to_string()))?;
    write_private(&path, &text)?;
    Ok(path)
}

/// Identities in `users` that `dir`'s dictionary lacks (empty when all are there).
pub fn missing_identities(dir: &Path, users: &[String]) -> Result<Vec<String>, RuntimeError> {
    let known = read_dictionary(&dir.join(PASSWORDS_FILE))?;
    Ok(users.iter().filter(|u| !known.contains_key(*u)).cloned().collect())
}

/// Makes a zenoh config join the authenticated bus of `dir`: a router checks (its policy,
/// and the dictionary or the CA), any other session presents `user`'s password or
/// certificate.
pub(crate) fn apply(
    config: &mut zenoh::Config,
    dir: &Path,
    role: Joining<'_>,
    proof: Proof,
) -> Result<(), RuntimeError> {
    if let Joining::Router = role {
        let policy_path = dir.join(POLICY_FILE);
        let policy = std::fs::read_to_string(&policy_path)
            .map_err(|e| RuntimeError::config(policy_path.display().to_string(), format!("cannot read: {e}")))?;
        config.insert_json5("access_control", &policy).map_err(|e| {
            RuntimeError::config(policy_path.display().to_string(), format!("not a zenoh access policy: {e}"))
        })?;
    }
    match proof {
        Proof::Password => apply_password(config, dir, role),
        Proof::Certificate => apply_certificate(config, dir, role),
    }
}

fn set_json(config: &mut zenoh::Config, key: &str, value: Value) -> Result<(), RuntimeError> {
    config.insert_json5(key, &value.to_string()).map_err(|e| RuntimeError::config(key, e.to_string()))
}

/// Mutual TLS: the router shows its certificate and asks for the client's; a client shows
/// its own and checks the router's against the CA (and the address it dialled).
fn apply_certificate(config: &mut zenoh::Config, dir: &Path, role: Joining<'_>) -> Result<(), RuntimeError> {
    let who = match role {
        Joining::Router => crate::certs::ROUTER,
        Joining::As(user) => user,
    };
    let files = crate::certs::presented(dir, who)?;
    let path = |p: &Path| json!(p.display().to_string());
    let side = if matches!(role, Joining::Router) { "listen" } else { "connect" };
    set_json(config, "transport/link/tls/root_ca_certificate", path(&files.ca))?;
    set_json(config, &format!("transport/link/tls/{side}_certificate"), path(&files.certificate))?;
    set_json(config, &format!("transport/link/tls/{side}_private_key"), path(&files.key))?;
    set_json(config, "transport/link/tls/enable_mtls", json!(true))?;
    set_json(config, "transport/link/tls/verify_name_on_connect", json!(true))
}

fn apply_password(config: &mut zenoh::Config, dir: &Path, role: Joining<'_>) -> Result<(), RuntimeError> {
    let dict = dir.join(PASSWORDS_FILE);
    let users = read_dictionary(&dict)?;
    let mut set = |key: &str, value: String| {
        config.insert_json5(key, &value).map_err(|e| RuntimeError::config(key, e.to_string()))
    };
    match role {
        Joining::Router => {
            let dict = std::fs::canonicalize(&dict).unwrap_or(dict);
            set("transport/auth/usrpwd/dictionary_file", json!(dict.display().to_string()).to_string())
        }
        Joining::As(user) => {
            let password = users.get(user).ok_or_else(|| {
                RuntimeError::config(
                    "--bus-user",
                    format!("{user:?} has no password in {} (see `react access init`)", dict.display()),
                )
            })?;
            set("transport/auth/usrpwd/user", json!(user).to_string())?;
            set("transport/auth/usrpwd/password", json!(password).to_string())
        }
    }
}

/// How a session joins an authenticated bus.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Joining<'a> {
    /// Accepts links and checks every message.
    Router,
    /// A client presenting this identity's password or certificate.
    As(&'a str),
}

pub(crate) fn check_user(user: &str) -> Result<(), RuntimeError> {
    let ok = !user.is_empty() && user.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.');
    if ok {
        Ok(())
    } else {
        Err(RuntimeError::config("identity", format!("{user:?}: use ASCII letters, digits, '-', '_' and '.'")))
    }
}

/// 32 characters from the operating system's generator (≈ 190 bits).
fn new_password() -> String {
    use rand::distributions::{Alphanumeric, DistString};
    Alphanumeric.sample_string(&mut rand::rngs::OsRng, 32)
}

pub(crate) fn create_private_dir(dir: &Path) -> Result<(), RuntimeError> {
    use std::os::unix::fs::DirBuilderExt;
    if dir.is_dir() {
        return Ok(());
    }
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .map_err(|e| RuntimeError::config(dir.display().to_string(), format!("cannot create: {e}")))
}

/// Writes `text` to `path` readable by its owner only, through a temporary file and a rename.
pub(crate) fn write_private(path: &Path, text: &str) -> Result<(), RuntimeError> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let err = |e: std::io::Error| RuntimeError::config(path.display().to_string(), format!("cannot write: {e}"));
    let tmp = path.with_extension("tmp");
    let _ = std::fs::remove_file(&tmp);
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(&tmp).map_err(err)?;
    f.write_all(text.as_bytes()).and_then(|()| f.sync_all()).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn identities_are_added_once_and_kept() {
        let dir = tempdir();
        let added = ensure_identities(&dir, &["a".into(), "b".into()]).unwrap();
        assert_eq!(added, ["a", "b"]);
        let first = read_dictionary(&dir.join(PASSWORDS_FILE)).unwrap();
        let added = ensure_identities(&dir, &["b".into(), "c".into()]).unwrap();
        assert_eq!(added, ["c"]);
        let second = read_dictionary(&dir.join(PASSWORDS_FILE)).unwrap();
        assert_eq!(first["a"], second["a"]);
        assert_eq!(first["b"], second["b"]);
        assert_ne!(second["a"], second["b"], "each identity gets its own password");
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.join(PASSWORDS_FILE)).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "the dictionary is private: {mode:o}");
        assert_eq!(missing_identities(&dir, &["a".into(), "z".into()]).unwrap(), ["z"]);
    }

    #[test]
    fn a_bad_dictionary_line_is_named() {
        let dir = tempdir();
        std::fs::write(dir.join(PASSWORDS_FILE), "a:1\nnocolon\n").unwrap();
        let e = read_dictionary(&dir.join(PASSWORDS_FILE)).expect_err("line 2");
        assert!(e.to_string().contains("passwords:2"), "{e}");
        assert!(ensure_identities(&dir, &["bad name".into()]).is_err());
    }

    #[test]
    fn the_policy_loads_into_zenoh_and_an_unknown_user_is_refused() {
        let dir = tempdir();
        ensure_identities(&dir, &["a".into()]).unwrap();
        let rights = Rights { user: "a".into(), publish: vec!["react/*/cmd".into()], ..Rights::default() };
        write_policy(&dir, &[rights], Proof::Password).unwrap();
        let mut config = zenoh::Config::default();
        apply(&mut config, &dir, Joining::Router, Proof::Password).unwrap();
        let acl = config.get_json("access_control").unwrap();
        assert!(acl.contains("publish-a") && acl.contains("react/*/cmd"), "{acl}");
        apply(&mut zenoh::Config::default(), &dir, Joining::As("a"), Proof::Password).unwrap();
        let e = apply(&mut zenoh::Config::default(), &dir, Joining::As("b"), Proof::Password)
            .expect_err("no such identity");
        assert!(e.to_string().contains("\"b\" has no password"), "{e}");
    }

    #[test]
    fn the_scheme_chooses_the_proof_and_a_mix_is_refused() {
        let eps = |v: &[&str]| v.iter().map(|e| e.to_string()).collect::<Vec<_>>();
        assert_eq!(Proof::of_endpoints("f", &eps(&["tcp/a:1", "tcp/b:2"])).unwrap(), Proof::Password);
        assert_eq!(Proof::of_endpoints("f", &eps(&["tls/a:1"])).unwrap(), Proof::Certificate);
        let e = Proof::of_endpoints("bus.connect", &eps(&["tls/a:1", "tcp/b:2"])).expect_err("a mix");
        assert!(e.to_string().contains("bus.connect") && e.to_string().contains("all tls/"), "{e}");
    }

    #[test]
    fn on_tls_identities_are_matched_by_certificate_and_clients_show_their_own() {
        let dir = tempdir();
        crate::certs::ensure_certificates(&dir, &["a".into()], &["127.0.0.1".into()]).unwrap();
        let rights = Rights { user: "a".into(), publish: vec!["react/*/cmd".into()], ..Rights::default() };
        let acl = access_control(std::slice::from_ref(&rights), Proof::Certificate);
        assert_eq!(acl["subjects"][0], json!({ "id": "a", "cert_common_names": ["a"] }));
        write_policy(&dir, &[rights], Proof::Certificate).unwrap();
        let mut router = zenoh::Config::default();
        apply(&mut router, &dir, Joining::Router, Proof::Certificate).unwrap();
        let tls = router.get_json("transport/link/tls").unwrap();
        assert!(tls.contains("router.key") && tls.contains("\"enable_mtls\":true"), "{tls}");
        let mut client = zenoh::Config::default();
        apply(&mut client, &dir, Joining::As("a"), Proof::Certificate).unwrap();
        let tls = client.get_json("transport/link/tls").unwrap();
        assert!(tls.contains("certs/a.key") && tls.contains("certs/a.pem") && tls.contains("ca.pem"), "{tls}");
        let e = apply(&mut zenoh::Config::default(), &dir, Joining::As("b"), Proof::Certificate).expect_err("no cert");
        assert!(e.to_string().contains("\"b\" has no certificate"), "{e}");
    }

    fn tempdir() -> PathBuf {
        let d = std::env::temp_dir().join(format!("react-access-{}-{}", std::process::id(), rand::random::<u64>()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }
}
