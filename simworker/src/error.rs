//! Typed errors of the simulator library. Every variant names what it refers to (the URDF file,
//! the element, the config field) so the message alone says what to fix.

use std::path::PathBuf;

use shared::env_config::EnvConfigError;

/// Building an environment failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EnvError {
    /// The robot description could not be loaded.
    #[error(transparent)]
    Urdf(#[from] UrdfError),
    /// A parameter of the `[env]` config is out of range.
    #[error(transparent)]
    Config(#[from] EnvConfigError),
    /// The config and the robot disagree (e.g. a colliding link the URDF does not have).
    #[error("env config error: `{field}`: {message}")]
    ConfigVsRobot {
        /// Dotted path of the config field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A batch needs at least one env.
    #[error("env config error: a batch needs at least one env (got 0)")]
    NoEnvs,
}

/// A URDF file that could not be read, parsed or used as the lift robot. `file` is the file
/// path, or `<embedded franka_panda.urdf>` for the URDF built into the binary.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum UrdfError {
    /// The file could not be read.
    #[error("URDF {path}: cannot read the file: {err}", path = path.display())]
    Read {
        /// The path that was opened.
        path: PathBuf,
        /// The I/O error.
        err: std::io::Error,
    },
    /// The text is not well-formed XML.
    #[error("URDF {file}: not well-formed XML: {message}")]
    Xml {
        /// File path or `<embedded …>`.
        file: String,
        /// The XML parser's message (with line:column).
        message: String,
    },
    /// One element is malformed or unusable, e.g. `<joint name="panda_joint3">` with a missing
    /// `<limit>` attribute, or a link with a mesh.
    #[error("URDF {file}: {element}: {message}")]
    Element {
        /// File path or `<embedded …>`.
        file: String,
        /// The element, as `<link name="…">`, `<joint name="…">` or `<robot>`.
        element: String,
        /// What is wrong with it.
        message: String,
    },
    /// An element the lift task needs is not in the file.
    #[error("URDF {file}: missing {element} (the lift task needs the Franka names: panda_joint1..7, panda_finger_joint1/2, panda_hand, panda_hand_tcp)")]
    Missing {
        /// File path or `<embedded …>`.
        file: String,
        /// The missing element, as `<joint name="…">` or `<link name="…">`.
        element: String,
    },
}
