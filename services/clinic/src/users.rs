//! The clinic's accounts: a user's [`Role`] (each including the one before it) and the
//! [`User`] record the users file holds. Below the config that loads them and the logins
//! (`crate::auth`) that check them.

use serde::Deserialize;

/// What a user may do. Each role includes the one before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Sees the robots it is given and their patients' histories; may press the protective
    /// stop (a safety action anyone watching a session must be able to take), nothing else.
    Viewer,
    /// Also starts, pauses, resumes and stops sessions and chooses controllers.
    Therapist,
    /// Also reads the audit trail; sees every robot whatever its list says.
    Admin,
}

impl Role {
    /// The role's name, as the users file writes it.
    pub fn name(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Therapist => "therapist",
            Role::Admin => "admin",
        }
    }
}

/// One account.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct User {
    /// The user name (1–32 of `A-Za-z0-9_-`).
    pub name: String,
    /// What the user may do.
    pub role: Role,
    /// The robots this user may see and command (by id); `"*"` is every robot.
    pub robots: Vec<String>,
    /// The password's argon2 hash in PHC form (`rehab clinic hash-password` prints one).
    pub password_argon2: String,
}

impl User {
    /// Whether the user may see (and command) this robot.
    pub fn may_see(&self, robot: &str) -> bool {
        self.role == Role::Admin || self.robots.iter().any(|r| r == "*" || r == robot)
    }
}
