//! Command line: `scan`, `reconstruct`, `sim-stack`, `check-profile`, and the rest below.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use reflectd_core::store::metadata::Artwork;
use tokio_util::sync::CancellationToken;

use crate::capture::CaptureEvent;
use crate::pool::ReconstructionPool;
use crate::scan::{self, Steering};
use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use reflectd_core::profile::Profile;
use reflectd_reconstruct::fit::Solver;
use reflectd_reconstruct::methods::{self, Method};
use reflectd_reconstruct::pipeline::{GlossyRegion, ModelChoice, Recipe, Report};

#[derive(Parser, Debug)]
#[command(
    name = "reflectd",
    version,
    about = "Capture daemon for museum reflectance imaging"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// How to reconstruct, shared by `scan` and `reconstruct`.
#[derive(clap::Args, Debug, Clone)]
pub struct RecipeArgs {
    /// Reconstruction method.
    #[arg(long, default_value = "fit", value_parser = method_parser())]
    method: &'static dyn Method,
    /// Reflectance model for the fit.
    #[arg(long, default_value = "auto", value_parser = PossibleValuesParser::new(ModelChoice::NAMES.map(|(n, _)| n)).map(|s| s.parse::<ModelChoice>().expect("one of the possible values")))]
    model: ModelChoice,
    /// 8-bit PNG mask of the varnished region (non-zero inside) for the uniform-specular
    /// correction (paintings paper §5.3); relative paths are taken from the stack folder.
    /// Without a mask, reflectd finds the varnished region from the first fit.
    #[arg(long, value_name = "PNG", conflicts_with = "no_correction")]
    glossy_mask: Option<PathBuf>,
    /// Skip the uniform-specular correction.
    #[arg(long)]
    no_correction: bool,
    /// Fit with the paper's Nelder–Mead simplex, the plain scalar reference (about 10x
    /// slower), instead of Levenberg–Marquardt with the analytic Jacobian.
    #[arg(long)]
    reference_simplex: bool,
    /// Reconstruct from disk a band of this many image rows at a time (frames larger than
    /// memory). Without it, bands are used only when the stack would not fit in memory.
    #[arg(long, value_name = "ROWS", value_parser = clap::value_parser!(u32).range(1..))]
    band_rows: Option<u32>,
}

/// The registered methods, each with its line of help.
fn method_parser() -> impl TypedValueParser<Value = &'static dyn Method> {
    let names = methods::METHODS
        .iter()
        .map(|m| PossibleValue::new(m.name()).help(m.about()));
    PossibleValuesParser::new(names)
        .map(|name| methods::find(&name).expect("one of the possible values"))
}

impl RecipeArgs {
    fn recipe(&self) -> Recipe {
        Recipe {
            method: self.method,
            model: self.model,
            glossy: match (&self.glossy_mask, self.no_correction) {
                (Some(path), _) => GlossyRegion::Mask(path.clone()),
                (None, true) => GlossyRegion::None,
                (None, false) => GlossyRegion::Detect,
            },
            solver: if self.reference_simplex {
                Solver::NelderMead
            } else {
                Solver::preferred()
            },
            band_rows: self.band_rows,
        }
    }
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Run a whole scan session: capture every light, merge HDR, reconstruct.
    Scan {
        /// Rig profile (TOML). Default: the embedded simulated 16-LED rig.
        #[arg(long)]
        profile: Option<PathBuf>,
        /// Session folder to create. Default: <output.root>/<time>-<profile name>.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Go on with the session in DIR that a crash or a kill interrupted: with the
        /// plan and reconstruction it was started with (its session.json), from its first
        /// frame that is not durable.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["profile", "out"])]
        resume: Option<PathBuf>,
        /// The museum's number for the object: in the manifest and every result file.
        #[arg(long, conflicts_with = "resume")]
        accession: Option<String>,
        /// The object's title, beside its number.
        #[arg(long, requires = "accession")]
        title: Option<String>,
        /// Record every frame's light dose in this light-dose ledger (SQLite; the
        /// daemon's `[dose] database`, by default `<data>/.reflectd-daemon/dose.sqlite`)
        /// under --accession, and refuse the scan, before any light, where its predicted
        /// dose exceeds what the artwork's budget has left (stopping dark at it).
        #[arg(
            long,
            value_name = "FILE",
            requires = "accession",
            conflicts_with = "resume"
        )]
        ledger: Option<PathBuf>,
        /// With --ledger: the artwork's sensitivity category (CIE 157:2004), whose
        /// default budget applies: high (15,000 lx·h a year), medium (150,000), low
        /// (600,000), irresponsive (no limit).
        #[arg(long, requires = "ledger", value_parser = parse_sensitivity, default_value = "high")]
        sensitivity: crate::dose::Sensitivity,
        /// With --ledger: the artwork's own budget, lx·h per twelve months, instead of
        /// its category's.
        #[arg(long, requires = "ledger")]
        light_budget_lx_h: Option<f64>,
        #[command(flatten)]
        recipe: RecipeArgs,
    },
    /// Reconstruct normal and albedo maps from a folder holding stack.json and its frames.
    Reconstruct {
        dir: PathBuf,
        /// Import this .lp or .dome capture into DIR first (DIR new or empty), as
        /// `import-lp FILE --out DIR` does.
        #[arg(long, value_name = "FILE")]
        lp: Option<PathBuf>,
        /// With --lp: every image's encoding, overriding what the files say.
        #[arg(long, requires = "lp")]
        encoding: Option<crate::import::Encoding>,
        /// Do part I of N (its band of rows) for a cluster: its next phase, once every
        /// part has finished the one before (fit; detect and refit where the §5.3
        /// correction needs them), into DIR/parts/. Then `--merge`.
        #[arg(long, value_name = "I/N", conflicts_with_all = ["lp", "merge"])]
        part: Option<reflectd_reconstruct::pipeline::parts::Part>,
        /// Assemble the maps of a reconstruction made with `--part I/N` once every part
        /// has finished every phase (the same maps as one run, bit for bit).
        #[arg(long, conflicts_with = "lp")]
        merge: bool,
        #[command(flatten)]
        recipe: RecipeArgs,
    },
    /// Turn an archive's RTI capture (JPEG, PNG or TIFF frames with a relight/RTIBuilder
    /// .lp, or a relight .dome) into a stack folder that `reconstruct` runs on.
    ImportLp {
        /// The .lp (its images named in it) or .dome (the image files of its folder,
        /// sorted by name).
        file: PathBuf,
        /// Stack folder to create (new or empty).
        #[arg(long)]
        out: PathBuf,
        /// Every image's encoding, overriding what the files say (PNG sRGB/iCCP/gAMA,
        /// ICC profiles; otherwise sRGB).
        #[arg(long)]
        encoding: Option<crate::import::Encoding>,
        /// A .dome's image folder (default: the .dome's own).
        #[arg(long, value_name = "DIR")]
        images: Option<PathBuf>,
    },
    /// The photometric-sampling paper's characterisation (§2): every pixel's luminance
    /// matrix (azimuth x zenith, per channel) and its SVD, into DIR/results/sampling/
    /// (triplets.bin, Figs. 3 and 4 as PNG, sampling.json). Needs a stack taken on
    /// concentric circles: an arm rig's session.
    Svd {
        /// A session or stack folder with stack.json.
        dir: PathBuf,
        /// Leading singular triplets stored per pixel and channel.
        #[arg(long, default_value_t = 3)]
        components: usize,
        /// Fig. 4's fixed azimuth and Fig. 3's frame (degrees; the grid's nearest).
        #[arg(long, default_value_t = 10.0)]
        azimuth: f64,
        /// Fig. 4's fixed zenith (degrees; the grid's nearest).
        #[arg(long, default_value_t = 30.0)]
        zenith: f64,
    },
    /// The photometric-sampling paper's reflectance transference (§3): the source
    /// session's luminance matrices moved onto a target's normals by normal correspondence
    /// (Eqs. 4, 6) with altered singular values (Eqs. 7–8), directly or through a sphere.
    /// Writes OUT/target/ (and OUT/sphere/), each a stack of the transferred database with
    /// a frame per sampled (azimuth, zenith), and OUT/transfer.json. A source not yet
    /// characterised is reconstructed with `--method sampling` first.
    Transfer {
        /// The source session or stack folder (an arm rig's concentric circles).
        source: PathBuf,
        /// The target: an EXR normal map (RGB = xyz, z toward the camera), an OBJ or PLY
        /// mesh (rendered from --view-azimuth/--view-elevation at --width x --height), or
        /// the word `sphere` for the paper's synthetic sphere (--sphere-size).
        #[arg(long)]
        target: String,
        /// Transfer onto a synthetic sphere first, then from it onto the target (§3.3).
        #[arg(long)]
        via_sphere: bool,
        /// The sphere's size in pixels.
        #[arg(long, default_value_t = reflectd_reconstruct::sampling::transfer::SPHERE_SIZE)]
        sphere_size: u32,
        /// A mesh target's image size and view (degrees, in the mesh's own axes; the front
        /// view looks from +z).
        #[arg(long, default_value_t = 150)]
        width: u32,
        #[arg(long, default_value_t = 150)]
        height: u32,
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        view_azimuth: f64,
        #[arg(long, default_value_t = 90.0, allow_negative_numbers = true)]
        view_elevation: f64,
        /// Render each database at AZIMUTH,ZENITH (degrees; the nearest sampled
        /// position) as a PNG beside its frames; repeat for more.
        #[arg(long, value_name = "AZIMUTH,ZENITH", value_parser = parse_pose)]
        render: Vec<(f64, f64)>,
        /// Copy the source's matrices unaltered (no Eq. 7): Fig. 6's comparison.
        #[arg(long)]
        no_weighting: bool,
        /// Eq. 4's window side (odd) and Gaussian sigma, pixels.
        #[arg(long, default_value_t = 5)]
        window: usize,
        #[arg(long, default_value_t = 1.0)]
        sigma: f32,
        /// Where the databases and transfer.json go.
        #[arg(long)]
        out: PathBuf,
    },
    /// The photometric-sampling paper's parametric eigenspace (§4, Eq. 9) of several
    /// sessions: each database's singular values per channel and every image projected
    /// on the first three components, as CSV and as Fig. 11's plots (PNG and SVG).
    Eigenspace {
        /// Session or stack folders, each optionally `DIR=LIGHT` to name its light
        /// character (default: the simulated scene's lighting, else "unlabelled").
        #[arg(required = true)]
        sessions: Vec<String>,
        /// Where the CSVs and plots go.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write what RTI viewers open: a PTM, an HSH .rti, the lights as .lp and .dome.
    Export {
        /// A stack folder (stack.json + frames).
        dir: PathBuf,
        /// PTM 1.2 LRGB (RTIViewer, relight) fitted from the frames.
        #[arg(long, value_name = "FILE")]
        ptm: Option<PathBuf>,
        /// Hemispherical-harmonics .rti as RTIBuilder writes it.
        #[arg(long, value_name = "FILE")]
        rti: Option<PathBuf>,
        /// HSH order for --rti: 2 (4 terms) or 3 (9 terms).
        #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(2..=3))]
        hsh_order: u8,
        /// Light directions, RTIBuilder/relight .lp.
        #[arg(long, value_name = "FILE")]
        lp: Option<PathBuf>,
        /// Light positions, relight .dome (JSON, millimetres).
        #[arg(long, value_name = "FILE")]
        dome: Option<PathBuf>,
    },
    /// Render a reconstructed stack under a new light (PNG preview and linear EXR).
    Relight {
        /// A stack folder with results/ from `reconstruct` or `scan`.
        dir: PathBuf,
        /// Light position in metres, world frame (x right, y up, z toward the camera),
        /// or with --directional the direction toward the light. Not with `--mode
        /// raking`, which places its own.
        #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
        light: Option<glam::DVec3>,
        /// Radiant intensity of the light (default 1, or the mean of the stack's lights).
        #[arg(long)]
        intensity: Option<f64>,
        /// Treat --light as a direction (a distant light).
        #[arg(long)]
        directional: bool,
        /// RTIViewer's enhancement modes: plain, specular (a strong narrow lobe, no
        /// colour), diffuse-gain, unsharp (normal unsharp masking) or raking.
        #[arg(long, default_value = "plain")]
        mode: String,
        /// A parameter of the mode, NAME=VALUE (repeat for more): specular takes kd, ks
        /// and exponent; diffuse-gain gain; unsharp gain and radius; raking elevation and
        /// azimuth (degrees).
        #[arg(long = "param", value_parser = parse_param)]
        params: Vec<(String, f64)>,
        /// Output PNG; the EXR goes beside it. Default: DIR/results/relit.png.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The reconstructed surface as a mesh for Blender, MeshLab and 3D viewers: binary PLY
    /// or OBJ by the file's extension, metres in the world frame, with normals and albedo
    /// colours.
    Mesh {
        /// A stack folder with results/ from `reconstruct` or `scan`.
        dir: PathBuf,
        /// The mesh file: .ply or .obj.
        #[arg(long)]
        out: PathBuf,
        /// Keep every N-th pixel in both directions (1: every pixel).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=1024))]
        step: u32,
    },
    /// Leave-one-out test (paintings paper §5.3): fit without each light in turn, predict
    /// it, report the image error per light and the spread of F0 and roughness.
    Evaluate {
        dir: PathBuf,
        #[command(flatten)]
        recipe: RecipeArgs,
        /// Evaluate every N-th pixel in each direction.
        #[arg(long, default_value_t = 4)]
        stride: usize,
    },
    /// Talk to an LED panel on a serial port (the firmware's wire protocol): identify it,
    /// light one LED (e.g. to check alignment), switch all off, or print its status.
    Light {
        /// Serial port, best a stable path such as /dev/serial/by-id/...
        #[arg(long, required_unless_present = "usb", conflicts_with = "usb")]
        port: Option<PathBuf>,
        #[arg(long, default_value_t = 115_200)]
        baud: u32,
        /// The panel's USB vendor interface instead: VID:PID or VID:PID:SERIAL, in hex.
        #[arg(long, value_parser = parse_usb_id)]
        usb: Option<reflectd_devices::usb::UsbId>,
        #[command(subcommand)]
        action: LightAction,
    },
    /// Serve the simulated LED panel (the firmware's own logic, with the profile's limits),
    /// or for an arm profile a GRBL-compatible arm controller, on a pseudo-terminal; print
    /// its path, and run until Ctrl-C: a device to point `reflectd light --port` or a
    /// serial-port profile at.
    Sim {
        /// Rig profile (TOML) whose lights.device limits the panel takes, or whose [arm]
        /// the controller serves. Default: the embedded simulated 16-LED rig.
        #[arg(long)]
        profile: Option<PathBuf>,
        /// Share of bytes the line corrupts, each way (fault injection).
        #[arg(long, default_value_t = 0.0)]
        corrupt_bytes: f64,
        /// Share of bytes the line loses, each way.
        #[arg(long, default_value_t = 0.0)]
        drop_bytes: f64,
        /// Every reply of the device this many ms late.
        #[arg(long, default_value_t = 0)]
        reply_delay_ms: u64,
        /// The device hears nothing for this many ms after its link opens (booting).
        #[arg(long, default_value_t = 0)]
        busy_ms: u64,
        /// Arm rigs: this axis (X, Y or Z) is stalled and never moves.
        #[arg(long)]
        stuck_axis: Option<char>,
        /// Arm rigs: the n-th move trips a hard limit (ALARM:1) halfway.
        #[arg(long)]
        alarm_at_move: Option<usize>,
    },
    /// Run the daemon: the HTTP API operators drive sessions through (see
    /// /api/v1/sessions), until Ctrl-C or SIGTERM. Default: the embedded simulated rig on
    /// 127.0.0.1:8080.
    Serve {
        /// The daemon's configuration (TOML: bind, profile, data, tokens; see
        /// deploy/reflectd.toml). The flags below override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Rig profile (TOML). Default: the embedded simulated 16-LED rig.
        #[arg(long)]
        profile: Option<PathBuf>,
        /// Address to listen on. Default: 127.0.0.1:8080. Beyond this machine, tokens
        /// are required.
        #[arg(long)]
        bind: Option<std::net::SocketAddr>,
        /// Folder for session folders. Default: the profile's output.root.
        #[arg(long)]
        data: Option<PathBuf>,
    },
    /// Make an access token for the daemon: prints the token (give it to its holder) and
    /// the [[tokens]] entry, with only its hash, for the daemon's configuration.
    Token {
        /// Whose token it is.
        #[arg(long)]
        name: String,
        /// `operator` (start and stop scans) or `viewer` (read only).
        #[arg(long, value_parser = ["operator", "viewer"])]
        role: String,
    },
    /// Write a simulated LED rig's stack folder (stack.json and a frame per LED) at any
    /// camera size, a band of rows at a time, without a capture: the frames a simulated
    /// scan takes of the artwork (no flat fields; each LED's true intensity in the
    /// manifest), for reconstructions of frames larger than memory.
    SimStack {
        /// Rig profile (TOML) with a simulated camera and LED panel. Default: the embedded
        /// simulated 16-LED rig.
        #[arg(long)]
        profile: Option<PathBuf>,
        /// The camera's width in pixels, over the profile's field of view (default: the
        /// profile's own).
        #[arg(long, value_parser = clap::value_parser!(u32).range(16..=20000))]
        width: Option<u32>,
        /// Its height, at the same pixel pitch about the same centre (default: the
        /// profile's aspect).
        #[arg(long, value_parser = clap::value_parser!(u32).range(16..=20000))]
        height: Option<u32>,
        /// Stack folder to create (new or empty).
        #[arg(long)]
        out: PathBuf,
        /// Rows rendered and written at a time.
        #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..))]
        band_rows: u32,
        /// Noise-free radiance frames, instead of the sensor's noise through the bracket
        /// and the HDR merge.
        #[arg(long)]
        no_noise: bool,
    },
    /// Validate rig profiles and print every problem found.
    CheckProfile {
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
}

#[derive(Subcommand, Debug)]
pub enum LightAction {
    Identify,
    /// Light LED `led` (every other off).
    On {
        led: usize,
        #[arg(long)]
        current: u16,
        /// Keep it lit (the panel's watchdog fed) until Ctrl-C or SIGTERM, then switch it
        /// off. Without it the LED is switched off again as the command exits (a check
        /// that it lights); killed outright, the panel's watchdog switches it off.
        #[arg(long)]
        hold: bool,
    },
    Off,
    Status,
}

pub fn main() -> ExitCode {
    init_tracing();
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn init_tracing() {
    use tracing_subscriber::filter::{LevelFilter, Targets};
    use tracing_subscriber::prelude::*;
    let filter: Targets = std::env::var("RUST_LOG")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| Targets::new().with_default(LevelFilter::INFO));
    tracing_subscriber::registry()
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_target(false),
        )
        .with(filter)
        .init();
}

/// The profile at `path`, or the embedded default rig.
fn load_profile(path: Option<&std::path::Path>) -> anyhow::Result<Profile> {
    Ok(match path {
        Some(path) => Profile::load(path)?,
        None => Profile::embedded_default(),
    })
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::SimStack {
            profile,
            width,
            height,
            out,
            band_rows,
            no_noise,
        } => {
            let mut profile = load_profile(profile.as_deref())?;
            if width.is_some() || height.is_some() {
                let width = width.unwrap_or(profile.camera.width);
                profile = crate::sim_stack::scaled_profile(&profile, width, height)?;
            }
            let options = crate::sim_stack::Options {
                band_rows,
                noise: !no_noise,
            };
            let written = crate::sim_stack::write(&profile, &out, &options)?;
            println!(
                "wrote {} frames of {} x {} to {} ({:.1} MB) in {:.1} s",
                written.frames,
                profile.camera.width,
                profile.camera.height,
                out.display(),
                written.bytes as f64 / 1e6,
                written.seconds
            );
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(unix)]
        Command::Sim {
            profile,
            corrupt_bytes,
            drop_bytes,
            reply_delay_ms,
            busy_ms,
            stuck_axis,
            alarm_at_move,
        } => {
            let profile = load_profile(profile.as_deref())?;
            if profile.arm.is_some() {
                let faults = reflectd_devices::sim_grbl::GrblFaults {
                    reply_delay: std::time::Duration::from_millis(reply_delay_ms),
                    busy_for: std::time::Duration::from_millis(busy_ms),
                    stuck_axis: stuck_axis.map(|a| a.to_ascii_uppercase()),
                    alarm_at_move,
                    ..Default::default()
                };
                let runtime =
                    tokio::runtime::Runtime::new().context("starting the async runtime")?;
                runtime.block_on(serve_sim_arm(&profile, faults))?;
                return Ok(ExitCode::SUCCESS);
            }
            for (name, share) in [
                ("--corrupt-bytes", corrupt_bytes),
                ("--drop-bytes", drop_bytes),
            ] {
                anyhow::ensure!(
                    (0.0..=0.5).contains(&share),
                    "{name} {share} is outside 0..=0.5"
                );
            }
            let faults = reflectd_devices::sim_wire::Faults {
                corrupt: corrupt_bytes,
                drop: drop_bytes,
                seed: 1,
                reply_delay: std::time::Duration::from_millis(reply_delay_ms),
                busy_for: std::time::Duration::from_millis(busy_ms),
            };
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            runtime.block_on(serve_sim_panel(&profile, faults))?;
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(not(unix))]
        Command::Sim { .. } => anyhow::bail!("pseudo-terminals need a Unix system"),
        Command::Light {
            port,
            baud,
            usb,
            action,
        } => {
            let connector: std::sync::Arc<dyn reflectd_devices::transport::Connector> =
                match (port, usb) {
                    (_, Some(id)) => {
                        std::sync::Arc::new(reflectd_devices::usb::UsbConnector { id })
                    }
                    (Some(path), None) => {
                        std::sync::Arc::new(reflectd_devices::transport::SerialConnector {
                            path,
                            baud,
                        })
                    }
                    (None, None) => anyhow::bail!("give --port or --usb"),
                };
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            runtime.block_on(light(connector, action))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::CheckProfile { files } => Ok(check_profiles(&files)),
        Command::Token { name, role } => {
            let token = crate::daemon::access::new_token();
            println!("token (give it to {name}; it is not stored): {token}");
            println!();
            println!("[[tokens]]");
            println!("name = {name:?}");
            println!("role = {role:?}");
            println!("sha256 = {:?}", crate::daemon::access::hash(&token));
            Ok(ExitCode::SUCCESS)
        }
        Command::Serve {
            config,
            profile,
            bind,
            data,
        } => {
            let file = match &config {
                Some(path) => {
                    let text = std::fs::read_to_string(path)
                        .with_context(|| format!("reading {}", path.display()))?;
                    crate::daemon::ConfigFile::from_toml(&text)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
                }
                None => crate::daemon::ConfigFile::from_toml("").expect("all keys have defaults"),
            };
            let profile = load_profile(profile.as_deref().or(file.profile.as_deref()))?;
            let data_dir = data
                .or(file.data)
                .unwrap_or_else(|| profile.output.root.clone());
            // The certificate's files are named relative to the configuration's folder.
            let beside =
                |p: std::path::PathBuf| match config.as_deref().and_then(std::path::Path::parent) {
                    Some(dir) if p.is_relative() => dir.join(p),
                    _ => p,
                };
            let tls = file.tls.map(|t| crate::daemon::tls::TlsFiles {
                cert: beside(t.cert),
                key: beside(t.key),
            });
            let config = crate::daemon::Config {
                bind: bind.unwrap_or(file.bind),
                profile,
                data_dir,
                tokens: file.tokens,
                requests_per_10s: file.requests_per_10s,
                tls,
                dose: file.dose,
            };
            let runtime = crate::daemon::runtime().context("starting the async runtime")?;
            runtime.block_on(async {
                let daemon = crate::daemon::Daemon::bind(config).await?;
                let scheme = if daemon.is_tls() { "https" } else { "http" };
                println!("serving on {scheme}://{}/api/v1/", daemon.addr);
                daemon.serve(shutdown_signal()).await
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Evaluate {
            dir,
            recipe,
            stride,
        } => {
            let (model, loo) =
                reflectd_reconstruct::pipeline::evaluate_dir(&dir, &recipe.recipe(), stride)
                    .with_context(|| format!("evaluating {}", dir.display()))?;
            println!(
                "{}: leave-one-out with the {} model on {} px",
                dir.display(),
                model.name(),
                loo.sample_pixels
            );
            for l in &loo.per_light {
                let spec = match (l.f0, l.sigma) {
                    (Some(f0), Some(s)) => format!("  F0 {f0:.5}  roughness {s:.5}"),
                    _ => String::new(),
                };
                println!(
                    "  light {:2}: image error {:.2} %{spec}",
                    l.light,
                    100.0 * l.rms_relative_error
                );
            }
            println!(
                "  mean image error {:.2} %",
                100.0 * loo.mean_rms_relative_error
            );
            if let (Some(f0), Some(s)) = (&loo.f0, &loo.sigma) {
                println!(
                    "  F0: mean {:.5} min {:.5} max {:.5} std {:.5}; roughness: mean {:.5} min {:.5} max {:.5} std {:.5}",
                    f0.mean, f0.min, f0.max, f0.std, s.mean, s.min, s.max, s.std
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Export {
            dir,
            ptm,
            rti,
            hsh_order,
            lp,
            dome,
        } => {
            use reflectd_reconstruct::export::{HshOrder, Request, export_dir};
            let request = Request {
                ptm,
                rti,
                hsh_order: if hsh_order == 2 {
                    HshOrder::Two
                } else {
                    HshOrder::Three
                },
                lp,
                dome,
            };
            let report = export_dir(&dir, &request)
                .with_context(|| format!("exporting {}", dir.display()))?;
            if let Some(white) = report.white {
                eprintln!(
                    "read the stack in {:.2} s; response {white:.4} is white (255)",
                    report.load_s
                );
            }
            for w in &report.written {
                println!(
                    "{} ({} bytes, {:.2} s)",
                    w.path.display(),
                    w.bytes,
                    w.seconds
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Relight {
            dir,
            light,
            intensity,
            directional,
            mode,
            params,
            out,
        } => {
            let given: Vec<(&str, f64)> = params.iter().map(|(k, v)| (k.as_str(), *v)).collect();
            let mode = reflectd_reconstruct::enhance::Mode::from_params(&mode, &given)?;
            let out = out.unwrap_or_else(|| dir.join("results/relit.png"));
            let light = light.map(|l| (l, directional));
            let written =
                reflectd_reconstruct::pipeline::relight(&dir, light, intensity, &mode, &out)
                    .with_context(|| format!("relighting {}", dir.display()))?;
            for path in written {
                println!("{}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Mesh { dir, out, step } => {
            let mesh = reflectd_reconstruct::mesh::of_stack(&dir, step as usize)
                .with_context(|| format!("meshing {}", dir.display()))?;
            mesh.write(&out)
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "{}: {} vertices, {} triangles",
                out.display(),
                mesh.positions.len(),
                mesh.faces.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Svd {
            dir,
            components,
            azimuth,
            zenith,
        } => {
            let options = reflectd_reconstruct::sampling::characterise::SvdOptions {
                components,
                azimuth_deg: azimuth,
                zenith_deg: zenith,
                ..Default::default()
            };
            svd(&dir, &options).with_context(|| format!("decomposing {}", dir.display()))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Transfer {
            source,
            target,
            via_sphere,
            sphere_size,
            width,
            height,
            view_azimuth,
            view_elevation,
            render,
            no_weighting,
            window,
            sigma,
            out,
        } => {
            use reflectd_reconstruct::sampling::correspond::CorrespondOptions;
            use reflectd_reconstruct::sampling::target::View;
            use reflectd_reconstruct::sampling::transfer::{
                SessionTransfer, TargetShape, TransferOptions,
            };
            let target = if target == "sphere" {
                TargetShape::Sphere(sphere_size)
            } else {
                TargetShape::File {
                    path: PathBuf::from(target),
                    view: View {
                        width,
                        height,
                        azimuth_deg: view_azimuth,
                        elevation_deg: view_elevation,
                        ..View::front(width, height)
                    },
                }
            };
            let request = SessionTransfer {
                target,
                via_sphere: via_sphere.then_some(sphere_size),
                options: TransferOptions {
                    correspond: CorrespondOptions { window, sigma },
                    weighting: !no_weighting,
                },
                renders: render,
                ..Default::default()
            };
            transfer(&source, &request, &out)
                .with_context(|| format!("transferring from {}", source.display()))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Eigenspace { sessions, out } => {
            eigenspace(&sessions, &out)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::ImportLp {
            file,
            out,
            encoding,
            images,
        } => {
            let options = crate::import::ImportOptions { encoding, images };
            let done = crate::import::import(&file, &out, &options)?;
            println!(
                "{}: {} frames of {}x{} px imported from {}",
                out.display(),
                done.frames,
                done.width,
                done.height,
                file.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Reconstruct {
            dir,
            lp,
            encoding,
            part,
            merge,
            recipe,
        } => {
            use reflectd_reconstruct::pipeline::parts::{self, PartStep};
            if let Some(part) = part {
                let step = parts::run_part(&dir, &recipe.recipe(), part)
                    .with_context(|| format!("part {part} of {}", dir.display()))?;
                match step {
                    PartStep::Ran {
                        phase,
                        next: Some(next),
                    } => println!(
                        "part {part}: phase {phase} done; run this again for phase {next} once every part has done {phase}"
                    ),
                    PartStep::Ran { phase, next: None } => println!(
                        "part {part}: phase {phase} done, its last; once every part is done: reflectd reconstruct {} --merge",
                        dir.display()
                    ),
                    PartStep::Finished => println!(
                        "part {part} had finished every phase; once every part is done: reflectd reconstruct {} --merge",
                        dir.display()
                    ),
                }
                return Ok(ExitCode::SUCCESS);
            }
            if merge {
                let report = parts::merge(&dir, &recipe.recipe())
                    .with_context(|| format!("merging the parts of {}", dir.display()))?;
                print_report(&dir, &report);
                return Ok(ExitCode::SUCCESS);
            }
            if let Some(file) = lp {
                let options = crate::import::ImportOptions {
                    encoding,
                    images: None,
                };
                crate::import::import(&file, &dir, &options)?;
            }
            // Nothing else runs beside a single-shot reconstruction: rayon's global pool
            // takes every core (the daemon's pool leaves one to a capture; `pool::Threads`).
            let report = reflectd_reconstruct::pipeline::reconstruct_dir(&dir, &recipe.recipe())
                .with_context(|| format!("reconstructing {}", dir.display()))?;
            print_report(&dir, &report);
            Ok(ExitCode::SUCCESS)
        }
        Command::Scan {
            profile,
            out,
            resume,
            accession,
            title,
            ledger,
            sensitivity,
            light_budget_lx_h,
            recipe,
        } => {
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            if let Some(dir) = resume {
                return runtime.block_on(scan(ScanStart::Resume(dir), None));
            }
            let ledger = ledger.map(|path| CliLedgerArgs {
                path,
                budget_lx_h: light_budget_lx_h
                    .or_else(|| crate::dose::Budgets::default().of(sensitivity)),
                budget_from: match light_budget_lx_h {
                    Some(_) => "--light-budget-lx-h".into(),
                    None => format!("sensitivity {}", sensitivity.name()),
                },
            });
            if let Some(b) = light_budget_lx_h.filter(|b| !(b.is_finite() && *b >= 0.0)) {
                anyhow::bail!(
                    "--light-budget-lx-h is {b}; give the artwork's budget in lx·h per twelve months, 0 or more"
                );
            }
            let profile = load_profile(profile.as_deref())?;
            let dir = out.unwrap_or_else(|| crate::scan::default_session_dir(&profile));
            let artwork = accession.map(|accession_number| Artwork {
                accession_number,
                title: title.unwrap_or_default(),
            });
            runtime.block_on(scan(
                ScanStart::New {
                    profile: Box::new(profile),
                    dir,
                    recipe: recipe.recipe(),
                    artwork,
                },
                ledger,
            ))
        }
    }
}

fn parse_sensitivity(text: &str) -> Result<crate::dose::Sensitivity, String> {
    serde_json::from_value(serde_json::Value::String(text.to_string()))
        .map_err(|_| format!("{text:?}: give high, medium, low or irresponsive"))
}

/// `reflectd scan --ledger FILE`: the ledger, and the artwork's budget.
struct CliLedgerArgs {
    path: PathBuf,
    budget_lx_h: Option<f64>,
    budget_from: String,
}

/// The CLI's scan commits each bracket's dose to the ledger under the artwork's number.
struct CliLedger {
    ledger: crate::dose::ledger::Ledger,
    session: String,
    accession_number: String,
}

impl crate::dose::DoseSink for CliLedger {
    fn record(&mut self, dose: &crate::dose::FrameDose) -> Result<(), String> {
        self.ledger
            .record(&self.session, &self.accession_number, dose)
            .map_err(|e| e.to_string())
    }

    fn end(&mut self, outcome: &str) -> Result<(), String> {
        self.ledger
            .end_session(&self.session, outcome)
            .map_err(|e| e.to_string())
    }
}

/// The scan's light dose: a meter for its capture, guarded by the ledger's budget where
/// `--ledger` was given (the plan refused here, before any light, if it would not fit),
/// and the account it starts from.
fn cli_meter(
    profile: &Profile,
    dir: &std::path::Path,
    artwork: Option<&Artwork>,
    ledger: Option<CliLedgerArgs>,
) -> anyhow::Result<(Option<crate::dose::Meter>, crate::dose::SessionDose)> {
    use crate::dose::{LUX_S_PER_LUX_H, SessionDose};
    let allowance = crate::dose::ALLOWANCE_S_PER_EXPOSURE;
    let prediction = crate::dose::predict(profile, None, allowance);
    let predicted_lx_h = prediction
        .as_ref()
        .map(|p| p.total_lux_s() / LUX_S_PER_LUX_H);
    let (Some(args), Some(artwork)) = (ledger, artwork) else {
        let account = SessionDose {
            predicted_lx_h,
            budget_from: "none: no --ledger".into(),
            ..SessionDose::default()
        };
        return Ok((
            crate::dose::Meter::new(profile, None, None, allowance),
            account,
        ));
    };
    let mut ledger = crate::dose::ledger::Ledger::open(&args.path)?;
    let used_lx_h = ledger
        .artwork(&artwork.accession_number)?
        .last_12_months_lx_h;
    let left_lx_h = args.budget_lx_h.map(|b| (b - used_lx_h).max(0.0));
    if let Some(budget_lx_h) = args.budget_lx_h {
        let Some(needed_lx_h) = predicted_lx_h else {
            return Err(crate::daemon::plan::PlanError::NoIlluminance {
                accession_number: artwork.accession_number.clone(),
                budget_lx_h,
            }
            .into());
        };
        let left = left_lx_h.unwrap_or(0.0);
        if needed_lx_h > left {
            return Err(crate::daemon::plan::PlanError::OverBudget {
                accession_number: artwork.accession_number.clone(),
                needed_lx_h,
                left_lx_h: left,
                budget_lx_h,
                used_lx_h,
                held: String::new(),
                fits: crate::dose::what_fits(
                    profile,
                    None,
                    left * LUX_S_PER_LUX_H,
                    allowance,
                    crate::dose::FitsAs::Profile,
                ),
            }
            .into());
        }
    }
    let session = format!("cli:{}", dir.display());
    ledger.begin_session(&session, &artwork.accession_number, args.budget_lx_h)?;
    let sink = CliLedger {
        ledger,
        session,
        accession_number: artwork.accession_number.clone(),
    };
    let account = SessionDose {
        predicted_lx_h,
        budget_lx_h: args.budget_lx_h,
        budget_from: args.budget_from,
        used_lx_h,
        left_lx_h,
        ..SessionDose::default()
    };
    let meter = crate::dose::Meter::new(
        profile,
        left_lx_h.map(|l| l * LUX_S_PER_LUX_H),
        Some(Box::new(sink)),
        allowance,
    );
    Ok((meter, account))
}

/// NAME=VALUE, a mode's parameter.
fn parse_param(text: &str) -> Result<(String, f64), String> {
    let (name, value) = text
        .split_once('=')
        .ok_or_else(|| format!("{text:?}: give NAME=VALUE, such as exponent=75"))?;
    let value = value
        .trim()
        .parse()
        .map_err(|_| format!("{text:?}: the value of {name} is not a number"))?;
    Ok((name.trim().to_string(), value))
}

fn parse_vec3(text: &str) -> Result<glam::DVec3, String> {
    let parts: Vec<f64> = text
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{text:?}: {e}; give three numbers, e.g. 0.3,0.1,0.4"))?;
    match parts[..] {
        [x, y, z] if x.is_finite() && y.is_finite() && z.is_finite() => {
            Ok(glam::DVec3::new(x, y, z))
        }
        _ => Err(format!(
            "{text:?}: give three finite numbers x,y,z, e.g. 0.3,0.1,0.4"
        )),
    }
}

fn check_profiles(files: &[PathBuf]) -> ExitCode {
    let mut ok = true;
    for file in files {
        match Profile::load(file) {
            Ok(p) => println!(
                "{}: ok ({}, {} lights)",
                file.display(),
                p.name,
                p.light_count()
            ),
            Err(e) => {
                ok = false;
                println!("{e}");
            }
        }
    }
    if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// A new session, or one to go on with.
enum ScanStart {
    New {
        profile: Box<Profile>,
        dir: PathBuf,
        recipe: Recipe,
        artwork: Option<Artwork>,
    },
    Resume(PathBuf),
}

async fn scan(start: ScanStart, ledger: Option<CliLedgerArgs>) -> anyhow::Result<ExitCode> {
    let (profile, dir, recipe, artwork, reopened) = match start {
        ScanStart::New {
            profile,
            dir,
            recipe,
            artwork,
        } => (*profile, dir, recipe, artwork, None),
        ScanStart::Resume(dir) => {
            let (record, session, reopened) = scan::reopen_session(&dir)?;
            let (profile, recipe) = record.plan()?;
            eprintln!(
                "{}: {} frames durable; {} listed after them taken again{}",
                dir.display(),
                reopened.frames,
                reopened.dropped_frames,
                match &reopened.torn_tail {
                    Some(_) =>
                        "; the journal's last line was cut short by the crash and is dropped",
                    None => "",
                }
            );
            for why in &reopened.rejected {
                eprintln!("  not trusted, taken again: {why}");
            }
            // The artwork is in the manifest already.
            (profile, dir, recipe, None, Some((record, session)))
        }
    };
    tracing::info!(profile = %profile.name, dir = %dir.display(), "scan starting");
    let cancel = CancellationToken::new();
    {
        let cancel = cancel.clone();
        tokio::spawn(async move {
            shutdown_signal().await;
            tracing::warn!("interrupted: turning the lights off and stopping");
            cancel.cancel();
        });
    }
    let passes = 1 + profile.calibration.white_board.is_some() as u64;
    let bar = ProgressBar::new(passes * profile.light_count() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} frames {msg}",
        )
        .expect("valid template"),
    );
    let mut on_event = |event: CaptureEvent| match event {
        CaptureEvent::LightStarted { light, .. } => bar.set_message(format!("light {light}")),
        CaptureEvent::Light { .. } => {}
        CaptureEvent::FrameWritten {
            frame,
            saturated_fraction,
            ..
        } => {
            bar.inc(1);
            tracing::debug!(frame, saturated_fraction, "frame written");
        }
        CaptureEvent::BracketRetaken { light, reason } => {
            bar.println(format!("light {light}: bracket taken again ({reason})"))
        }
        // Without a control (the CLI), a device fault ends the capture instead.
        CaptureEvent::Suspended { reason, .. } => bar.println(format!("suspended: {reason}")),
    };
    // The dose is reckoned on every scan; with --ledger it is recorded and guarded.
    let (mut meter, mut account) = cli_meter(&profile, &dir, artwork.as_ref(), ledger)?;
    let steering = Steering {
        on_event: &mut on_event,
        cancel: &cancel,
        control: None,
        dose: meter.as_mut(),
    };
    let lights = reopened
        .as_ref()
        .and_then(|(record, _)| record.lights.clone());
    let plan = scan::Plan {
        profile: &profile,
        lights: lights.as_deref(),
        recipe: &recipe,
        artwork: artwork.as_ref(),
    };
    let mut operator = AtTheTerminal { bar: bar.clone() };
    let outcome = async {
        plan.check()?;
        let sim = match profile.is_simulated() {
            true => Some(scan::build_sim_rig(&profile).await?),
            false => None,
        };
        let source = match &sim {
            Some(rig) => scan::RigSource::Simulated {
                rig,
                links: scan::Links::of_profile(&profile),
            },
            None => scan::RigSource::Real,
        };
        let rig = scan::open_rig(&profile, source).await?;
        // One scan: its fit starts only after its capture ends, so it takes every core.
        let pool = ReconstructionPool::start(crate::pool::Threads::EveryCore)?;
        let nobody = std::sync::Arc::new(|_| {});
        match reopened {
            Some((_, session)) => {
                let cancel = steering.cancel.clone();
                let captured =
                    scan::resume_capture(plan, rig, session, Some(&mut operator), steering).await?;
                let report = pool.reconstruct(captured.intake, nobody, cancel).await?;
                Ok(scan::ScanOutcome {
                    dir: captured.dir,
                    capture: captured.summary,
                    report,
                })
            }
            None => {
                scan::scan(
                    plan,
                    rig,
                    &dir,
                    Some(&mut operator),
                    steering,
                    &pool,
                    nobody,
                )
                .await
            }
        }
    }
    .await;
    bar.finish_and_clear();
    if let Some(meter) = &mut meter {
        let how = match &outcome {
            Ok(_) => "completed",
            Err(e) if e.is_cancelled() => "aborted",
            Err(_) => "failed",
        };
        if let Err(e) = meter.end(how) {
            eprintln!("the ledger's end of this session: {e}");
        }
        let frames = std::fs::read_to_string(dir.join("stack.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<crate::store::manifest::StackManifest>(&t).ok())
            .map_or(0, |m| m.frames.len());
        account.add(meter.spent_lux_s());
        account.frames = frames as u64;
        eprintln!(
            "light dose: {:.6} lx·h at the artwork's brightest point ({} frames{})",
            account.session_lx_h,
            frames,
            match account.left_lx_h {
                Some(left) => format!(", {left:.4} lx·h of its budget left"),
                None => String::new(),
            }
        );
        if let Err(e) = crate::dose::add_to_report(&dir, &account) {
            eprintln!("the report's light dose: {e}");
        }
    }
    if outcome.is_err() && dir.join("stack.json").is_file() {
        eprintln!(
            "the frames taken so far are kept in {}: once the cause below is put right, `reflectd scan --resume {}` goes on from there",
            dir.display(),
            dir.display()
        );
    }
    let outcome = outcome.with_context(|| format!("scan into {}", dir.display()))?;
    tracing::info!(
        frames = outcome.capture.frames,
        exposures = outcome.capture.exposures,
        "capture complete"
    );
    print_report(&outcome.dir, &outcome.report);
    Ok(ExitCode::SUCCESS)
}

/// The operator at the terminal, who lays the white board and takes it away when asked.
struct AtTheTerminal {
    bar: ProgressBar,
}

#[async_trait::async_trait]
impl scan::Operator for AtTheTerminal {
    async fn ask(&mut self, step: scan::OperatorStep) -> Result<(), scan::ScanError> {
        let instruction = step.instruction();
        let mut ask = instruction[..1].to_uppercase();
        ask.push_str(&instruction[1..]);
        self.bar.suspend(|| println!("{ask}, then press Enter."));
        let answered = tokio::task::spawn_blocking(|| {
            let mut line = String::new();
            std::io::stdin().read_line(&mut line).map(|n| n > 0)
        })
        .await
        .map_err(|e| scan::ScanError::Operator(e.to_string()))?
        .map_err(|e| scan::ScanError::Operator(e.to_string()))?;
        answered
            .then_some(())
            .ok_or_else(|| scan::ScanError::Operator("no answer: standard input is closed".into()))
    }
}

/// Ctrl-C, or SIGTERM from a service manager.
#[cfg(unix)]
async fn serve_sim_panel(
    profile: &Profile,
    faults: reflectd_devices::sim_wire::Faults,
) -> anyhow::Result<()> {
    use reflectd_core::profile::LightDevice;
    use reflectd_devices::sim_wire::{self, ClockedPanel};
    use reflectd_devices::transport::Pty;
    use std::io::Write;
    let LightDevice::Sim {
        max_current_ma,
        max_on_time_ms,
        watchdog_ms,
        ..
    } = profile.lights.device
    else {
        anyhow::bail!(
            "rig profile {} has no simulated LED panel to serve (lights.device.backend is not \"sim\")",
            profile.name
        );
    };
    let limits = reflectd_firmware::PanelLimits {
        led_count: profile.lights.leds.len().min(reflectd_firmware::MAX_LEDS) as u8,
        max_current_ma,
        max_on_time_ms,
        watchdog_ms,
    };
    let panel = ClockedPanel::new(reflectd_firmware::Panel::try_new(limits)?);
    let pty = Pty::open().context("opening a pseudo-terminal")?;
    let served = pty.transport().context("serving the panel")?;
    println!("panel: {}", pty.path.display());
    std::io::stdout().flush()?;
    let host: std::sync::Arc<dyn sim_wire::PanelHost> = panel.clone();
    let server = tokio::spawn(sim_wire::serve(served, host, faults));
    // Say what the panel does, as its LEDs would show it.
    let watch = async {
        let mut shown = None;
        loop {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            let (lit, fault) = {
                let p = panel.lock().unwrap_or_else(|e| e.into_inner());
                let now = p.now_ms();
                let status = p.panel.status(now);
                (status.lit, status.last_fault)
            };
            if lit != shown {
                match lit {
                    Some((led, ma)) => println!("LED {led} on at {ma} mA"),
                    None => match fault {
                        Some(fault) => println!("all off ({fault})"),
                        None => println!("all off"),
                    },
                }
                let _ = std::io::stdout().flush();
                shown = lit;
            }
        }
    };
    tokio::select! {
        _ = watch => {}
        _ = shutdown_signal() => {}
    }
    server.abort();
    drop(pty);
    Ok(())
}

/// Serve a GRBL-compatible controller for the profile's simulated arm on a
/// pseudo-terminal until Ctrl-C or SIGTERM, saying where the lamp is whenever it switches.
#[cfg(unix)]
async fn serve_sim_arm(
    profile: &Profile,
    faults: reflectd_devices::sim_grbl::GrblFaults,
) -> anyhow::Result<()> {
    use reflectd_devices::sim_grbl::{self, ArmHost, GrblSimConfig};
    use reflectd_devices::{LampPose, transport::Pty};
    use std::io::Write;
    use std::sync::Mutex;

    /// Prints the lamp's switching, with where the arm holds it.
    #[derive(Default)]
    struct Printer(Mutex<(Option<LampPose>, Option<u16>)>);
    impl ArmHost for Printer {
        fn set_pose(&self, pose: LampPose, _homed: bool) {
            self.0.lock().unwrap_or_else(|e| e.into_inner()).0 = Some(pose);
        }
        fn set_lamp(&self, current_ma: Option<u16>) {
            let mut state = self.0.lock().unwrap_or_else(|e| e.into_inner());
            if state.1 == current_ma {
                return;
            }
            state.1 = current_ma;
            let at = state.0.map_or(String::new(), |p| {
                format!(
                    " at azimuth {:.1}, zenith {:.1} deg",
                    p.azimuth_deg, p.zenith_deg
                )
            });
            match current_ma {
                Some(ma) => println!("lamp on ({ma} mA){at}"),
                None => println!("lamp off{at}"),
            }
            let _ = std::io::stdout().flush();
        }
    }

    let config = GrblSimConfig::from_profile(profile).with_context(|| {
        format!(
            "rig profile {} has no simulated arm to serve (arm.device.backend is not \"sim\")",
            profile.name
        )
    })?;
    let pty = Pty::open().context("opening a pseudo-terminal")?;
    let served = pty.transport().context("serving the arm")?;
    println!("arm: {}", pty.path.display());
    std::io::stdout().flush()?;
    let host: std::sync::Arc<dyn ArmHost> = std::sync::Arc::new(Printer::default());
    tokio::select! {
        _ = sim_grbl::serve(served, host, config, faults) => {}
        _ = shutdown_signal() => {}
    }
    drop(pty);
    Ok(())
}

/// `VID:PID` or `VID:PID:SERIAL`, ids in hex.
fn parse_usb_id(text: &str) -> Result<reflectd_devices::usb::UsbId, String> {
    let mut parts = text.splitn(3, ':');
    let hex = |part: Option<&str>, what: &str| {
        let part = part.ok_or(format!("{text:?}: give VID:PID in hex, e.g. 2e8a:000a"))?;
        u16::from_str_radix(part.trim_start_matches("0x"), 16)
            .map_err(|e| format!("{text:?}: the {what} {part:?} is not a 16-bit hex number ({e})"))
    };
    Ok(reflectd_devices::usb::UsbId {
        vendor_id: hex(parts.next(), "vendor id")?,
        product_id: hex(parts.next(), "product id")?,
        serial: parts.next().map(str::to_string),
    })
}

async fn light(
    connector: std::sync::Arc<dyn reflectd_devices::transport::Connector>,
    action: LightAction,
) -> anyhow::Result<()> {
    use reflectd_devices::LightSource;
    use reflectd_devices::panel::{LinkConfig, WirePanel};
    let name = connector.name();
    let config = LinkConfig {
        // An operator at a prompt: say so soon if the port is wrong.
        reconnect_for: std::time::Duration::from_secs(2),
        ..LinkConfig::default()
    };
    let mut panel = WirePanel::spawn(connector, config);
    match action {
        LightAction::Identify => {
            let info = panel.identify().await.with_context(|| name.clone())?;
            println!(
                "{}: {} LEDs, up to {} mA, firmware {}",
                info.model, info.count, info.max_current_ma, info.firmware
            );
        }
        LightAction::On { led, current, hold } => {
            panel
                .set(led, current)
                .await
                .with_context(|| name.clone())?;
            println!("LED {led} on at {current} mA");
            if hold {
                shutdown_signal().await;
            }
            // Not left to the driver's own last all-off, which races the exit.
            panel.all_off().await.with_context(|| name.clone())?;
            println!("all off");
        }
        LightAction::Off => {
            panel.all_off().await.with_context(|| name.clone())?;
            println!("all off");
        }
        LightAction::Status => {
            let s = panel.status().await.with_context(|| name.clone())?;
            match s.lit {
                Some((led, ma)) => println!("LED {led} on at {ma} mA"),
                None => println!("all off"),
            }
            println!("on-time per LED (ms): {:?}", s.on_time_ms);
            if let Some(fault) = s.last_fault {
                println!("last fault: {fault}");
            }
        }
    }
    Ok(())
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// `reflectd eigenspace`: every session's Eq. 9, then the tables, the plots, and how
/// well the databases' cumulative singular values separate by light.
fn eigenspace(sessions: &[String], out: &std::path::Path) -> anyhow::Result<()> {
    use reflectd_reconstruct::sampling::{eigenspace, plot};
    let mut spaces = Vec::with_capacity(sessions.len());
    for (k, arg) in sessions.iter().enumerate() {
        let (dir, light) = match arg.split_once('=') {
            Some((dir, light)) => (std::path::PathBuf::from(dir), Some(light.to_string())),
            None => (std::path::PathBuf::from(arg), None),
        };
        let stack = reflectd_core::store::manifest::Stack::open(&dir)?;
        let light = light.unwrap_or_else(|| {
            stack
                .manifest
                .capture
                .as_ref()
                .and_then(|c| {
                    // A transferred database keeps its source's capture.
                    c.pointer("/scene/lighting")
                        .or_else(|| c.pointer("/source_capture/scene/lighting"))
                })
                .and_then(|l| l.as_str())
                .unwrap_or("unlabelled")
                .to_string()
        });
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| format!("database {k}"));
        eprintln!("[{}/{}] {} ({light})", k + 1, sessions.len(), dir.display());
        let space = eigenspace::eigenspace_of_stack(&dir, &name, &light, None)
            .with_context(|| format!("decomposing {}", dir.display()))?;
        spaces.push(space);
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    for path in eigenspace::write_tables(&spaces, out)? {
        println!("{}", path.display());
    }
    for path in plot::write_plots(&spaces, out)? {
        println!("{}", path.display());
    }
    let by_curve =
        eigenspace::nearest_centroid_accuracy(&eigenspace::cumulative_features(&spaces, 3));
    let by_colour =
        eigenspace::nearest_centroid_accuracy(&eigenspace::chromatic_features(&spaces, 3));
    let lights: std::collections::BTreeSet<&str> =
        spaces.iter().map(|s| s.light.as_str()).collect();
    if lights.len() < 2 {
        println!(
            "every database is under one light ({}): name each with DIR=LIGHT to see how they separate",
            lights.into_iter().collect::<Vec<_>>().join(", ")
        );
    } else if let (Ok(curve), Ok(colour)) = (by_curve, by_colour) {
        println!(
            "the light character told from each held-out database (nearest centroid): by the R/G/B shares of the leading singular values {:.1} %, by each channel's normalised cumulative curve {:.1} %",
            100.0 * colour,
            100.0 * curve
        );
    }
    Ok(())
}

/// `AZIMUTH,ZENITH` in degrees.
fn parse_pose(text: &str) -> Result<(f64, f64), String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    match parts[..] {
        [a, z] => match (a.parse::<f64>(), z.parse::<f64>()) {
            (Ok(a), Ok(z)) if a.is_finite() && (0.0..=90.0).contains(&z) => Ok((a, z)),
            _ => Err(format!(
                "{text:?}: give AZIMUTH,ZENITH in degrees, the zenith 0 to 90"
            )),
        },
        _ => Err(format!("{text:?}: give AZIMUTH,ZENITH, e.g. 30,40")),
    }
}

/// `reflectd transfer`: characterise the source where it has not been, then transfer,
/// telling each step.
fn transfer(
    source: &std::path::Path,
    request: &reflectd_reconstruct::sampling::transfer::SessionTransfer,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    use reflectd_reconstruct::methods::{Listener, PhotometricSampling, Stage};
    use reflectd_reconstruct::sampling::characterise::{SAMPLING_DIR, SvdOptions, TRIPLETS_FILE};
    use reflectd_reconstruct::sampling::transfer;
    let results = source.join(reflectd_reconstruct::results::RESULTS_DIR);
    if !results.join("normal.exr").is_file() {
        eprintln!(
            "{} has no normals yet: reconstructing it with --method sampling",
            source.display()
        );
        let recipe = Recipe {
            method: &PhotometricSampling,
            ..Recipe::default()
        };
        reflectd_reconstruct::pipeline::reconstruct_dir(source, &recipe)?;
    } else if !results.join(SAMPLING_DIR).join(TRIPLETS_FILE).is_file() {
        eprintln!(
            "{} is not characterised yet: decomposing its luminance matrices",
            source.display()
        );
        svd(source, &SvdOptions::default())?;
    }
    struct Steps;
    impl Listener for Steps {
        fn stage(&self, stage: Stage) {
            match stage {
                Stage::Correspondence => eprintln!("matching normals (Eqs. 4, 6)"),
                Stage::Transference => eprintln!("altering singular values (Eqs. 7, 8)"),
                Stage::Writing => eprintln!("writing the transferred database"),
                _ => {}
            }
        }
    }
    let report = transfer::transfer_session(source, request, out, &Steps)?;
    for step in &report.steps {
        println!(
            "{}: {}x{} px, {} on the object, {} frames; matched normals differ by {:.2} deg on average (p95 {:.2}); {} px matched outside their sector",
            out.join(&step.database).display(),
            step.width,
            step.height,
            step.target_pixels,
            step.frames,
            step.mean_normal_difference_deg,
            step.p95_normal_difference_deg,
            step.fallback_pixels,
        );
    }
    println!(
        "correspondence {:.2} s, transfer {:.2} s, writing {:.2} s; {}",
        report.timings.correspond_s,
        report.timings.transfer_s,
        report.timings.write_s,
        out.join(transfer::TRANSFER_REPORT).display()
    );
    Ok(())
}

/// `reflectd svd`: the characterisation with a progress bar, then what it found.
fn svd(
    dir: &std::path::Path,
    options: &reflectd_reconstruct::sampling::characterise::SvdOptions,
) -> anyhow::Result<()> {
    use reflectd_reconstruct::methods::{Listener, Stage};
    use reflectd_reconstruct::sampling::characterise;
    struct Bar(ProgressBar);
    impl Listener for Bar {
        fn stage(&self, stage: Stage) {
            if let Stage::Svd { done, total } = stage {
                self.0.set_length(total as u64);
                self.0.set_position(done as u64);
            }
        }
    }
    let stack = reflectd_core::store::manifest::Stack::open(dir)?;
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} px")
            .expect("valid template"),
    );
    let report = characterise::characterise(&stack, options, &Bar(bar.clone()))?;
    bar.finish_and_clear();
    let three = report.energy_in_three();
    let at = |e: &Vec<f64>| e.get(options.components).copied().unwrap_or(0.0);
    println!(
        "{}: {}x{} px, {} azimuths x {} zeniths; the first three components hold {:.2} / {:.2} / {:.2} % of the energy (R/G/B); rank-{} error {:.4} / {:.4} / {:.4}; mean sigma1 {:.4} / {:.4} / {:.4}",
        dir.display(),
        report.width,
        report.height,
        report.azimuths_deg.len(),
        report.zeniths_deg.len(),
        100.0 * three.r,
        100.0 * three.g,
        100.0 * three.b,
        options.components,
        at(&report.relative_error.r),
        at(&report.relative_error.g),
        at(&report.relative_error.b),
        report.mean_sigma.r[0],
        report.mean_sigma.g[0],
        report.mean_sigma.b[0],
    );
    let folder = dir
        .join(reflectd_reconstruct::results::RESULTS_DIR)
        .join(characterise::SAMPLING_DIR);
    println!("{}", folder.display());
    Ok(())
}

fn print_report(dir: &std::path::Path, report: &Report) {
    let results = dir.join(reflectd_reconstruct::results::RESULTS_DIR);
    println!(
        "{}: {}x{} px, {} lights, method {} {} ({} valid px, fit {:.2} s on {} threads)",
        dir.display(),
        report.width,
        report.height,
        report.lights,
        report.method.name(),
        report.fit().map(|f| f.model.name()).unwrap_or(""),
        report.valid_pixels,
        report.timings.fit_s,
        report.threads
    );
    if let Some(c) = report.fit().and_then(|f| f.correction.as_ref()) {
        println!(
            "  uniform specular (§5.3) over {} px from {} px: F0 {:.5}, roughness {:.5}",
            c.region_pixels, c.selected_pixels, c.f0, c.sigma
        );
    }
    if let Some(gt) = &report.ground_truth {
        let line = |name: &str, r: &reflectd_reconstruct::evaluate::RegionErrors| {
            println!(
                "  normal error {name:>6}: mean {:.2} deg, median {:.2}, p95 {:.2} ({} px); albedo median ratio {:.3}",
                r.normal.mean_deg,
                r.normal.median_deg,
                r.normal.p95_deg,
                r.normal.pixels,
                r.albedo.median_ratio[1]
            );
            if let Some(s) = &r.specular {
                println!(
                    "  {name:>19}: F0 {:.4} (true {:.4}), roughness {:.4} (true {:.4})",
                    s.f0_mean, s.f0_true_mean, s.roughness_mean, s.roughness_true_mean
                );
            }
        };
        line("all", &gt.all);
        if let Some(m) = &gt.matte {
            line("matte", m);
        }
        if let Some(g) = &gt.glossy {
            line("glossy", g);
        }
    }
    println!("  maps and report.json in {}", results.display());
}
