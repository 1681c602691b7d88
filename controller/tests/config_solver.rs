//! The `[solver]` table reaches the solver: the file's defaults are the solver's and the
//! core's, each key sets its field, and bad values are refused naming the key.

use controller::Params;
use controller::config::{Config, ConfigError};

fn err_of(text: &str) -> ConfigError {
    Config::from_toml_str(text, "test.toml").expect_err("config must be refused")
}

#[test]
fn the_files_defaults_are_the_cores_defaults() {
    let d = Config::default();
    assert_eq!(Params::from_config(&d), Params::default());
    assert_eq!(
        controller::solver::SolverSettings::from_config(&d.solver),
        controller::solver::SolverSettings::default()
    );
    let mut other = Config::default();
    other.solver.mu_grow = 4.0;
    assert_ne!(Params::from_config(&other), Params::default());
}

#[test]
fn solver_settings_reach_the_mpc_and_bad_ones_are_refused_naming_the_key() {
    let d = Config::default();
    let mpc = controller::mpc::Mpc::new(&controller::Params::from_config(&d));
    let ddp = mpc.solver();
    assert_eq!(ddp.settings, controller::solver::SolverSettings::default());
    assert_eq!(ddp.settings.pin_sweeps, controller::ddp::PIN_SWEEPS);
    assert_eq!(
        ddp.settings.infeasible_patience,
        controller::ddp::INFEASIBLE_PATIENCE
    );
    assert!(ddp.settings.infeasible_on_fail);
    assert!(ddp.settings.corridor_edges);
    assert_eq!(ddp.settings.stall_patience, controller::ddp::STALL_PATIENCE);
    assert!(ddp.settings.edge_ties);
    assert_eq!(ddp.settings.stop_decrease, controller::ddp::STOP_DECREASE);
    let off = Config::from_toml_str(
        "[solver]\nactive_set_sweeps = 0\ninfeasible_patience = 8\nstop_crossed_on_failed_search = false\n\
         corridor_edges = false\nstall_patience = 11\nedge_ties = false\nstop_decrease = 0.25\n",
        "off.toml",
    )
    .expect("the solver settings of that config are valid");
    let mpc = controller::mpc::Mpc::new(&controller::Params::from_config(&off));
    let ddp = mpc.solver();
    assert_eq!(
        (
            ddp.settings.pin_sweeps,
            ddp.settings.infeasible_patience,
            ddp.settings.infeasible_on_fail,
            ddp.settings.corridor_edges,
            ddp.settings.stall_patience,
            ddp.settings.edge_ties,
            ddp.settings.stop_decrease
        ),
        (0, 8, false, false, 11, false, 0.25)
    );
    let msg = err_of("[solver]\nstop_decrease = 2.0\n").to_string();
    assert!(
        msg.contains("solver.stop_decrease") && msg.contains("[0, 1]"),
        "{msg}"
    );
    let msg = err_of("[solver]\nstall_patience = 1001\n").to_string();
    assert!(
        msg.contains("solver.stall_patience") && msg.contains("[0, 1000]"),
        "{msg}"
    );
    let msg = err_of("[solver]\ncorridor_edges = \"on\"\n").to_string();
    assert!(msg.contains("corridor_edges"), "{msg}");
    let msg = err_of("[solver]\ninfeasible_patience = 0\n").to_string();
    assert!(
        msg.contains("solver.infeasible_patience") && msg.contains("[1, 1000]"),
        "{msg}"
    );
    let msg = err_of("[solver]\nactive_set_sweeps = 5000\n").to_string();
    assert!(msg.contains("solver.active_set_sweeps"), "{msg}");
    let msg = err_of("[solver]\nstop_crossed_on_failed_search = 1\n").to_string();
    assert!(msg.contains("stop_crossed_on_failed_search"), "{msg}");
    assert!(
        mpc.polish && !mpc.phase1_warm && mpc.certify_warm,
        "defaults: polish on, phase-1 warm off, warm certificates on"
    );
    let swapped = Config::from_toml_str(
        "[solver]\ninterior_point_polish = false\nphase1_warm = true\ncold_retry = true\n\
         lateral_phase1 = true\ncertify_warm = false\n",
        "swapped.toml",
    )
    .expect("valid");
    let m2 = controller::mpc::Mpc::new(&controller::Params::from_config(&swapped));
    assert!(!m2.polish && m2.phase1_warm && m2.cold_retry && m2.lateral_phase1 && !m2.certify_warm);
    assert!(!mpc.cold_retry, "default: no cold retry");
    assert!(!mpc.lateral_phase1, "default: no exact lateral phase 1");
    let msg = err_of("[solver]\ncertify_warm = 2\n").to_string();
    assert!(msg.contains("certify_warm"), "{msg}");
    let msg = err_of("[solver]\ninterior_point_polish = \"yes\"\n").to_string();
    assert!(msg.contains("interior_point_polish"), "{msg}");
}

#[test]
fn solver_tunables_reach_the_ddp_and_bad_ones_are_refused_naming_the_key() {
    let c = Config::from_toml_str(
        "[solver]\nmu_start = 1e-4\nmu_grow = 4.0\nmu_shrink = 0.5\nmin_step = 0.001\n\
         retry_min_step = 0.125\nline_search_start = 2.0\nline_search_resume = 0.0\n\
         curvature = false\ncurvature_step = 0.5\ncurvature_after_any_step = true\n\
         follow_bounds = true\ncarry_active_set = false\n\
         cold_start_from_corridor = true\nwarm_start_from_policy = true\n",
        "tuned.toml",
    )
    .expect("the solver tunables of that config are valid");
    let mpc = controller::mpc::Mpc::new(&controller::Params::from_config(&c));
    let s = mpc.solver().settings;
    assert_eq!(
        (
            s.mu_start,
            s.mu_grow,
            s.mu_shrink,
            s.min_step,
            s.retry_min_step
        ),
        (1e-4, 4.0, 0.5, 0.001, 0.125)
    );
    assert_eq!((s.ls_start, s.ls_resume, s.curvature_step), (2.0, 0.0, 0.5));
    assert!(!s.curvature && s.curvature_any_alpha && s.follow_bounds && !s.pin_carry);
    assert!(mpc.cold_start && mpc.track);
    let d = controller::mpc::Mpc::new(&controller::Params::default());
    assert!(!d.cold_start && !d.track, "defaults: both starts off");

    let msg = err_of("[solver]\nmu_grow = 1.0\n").to_string();
    assert!(
        msg.contains("solver.mu_grow") && msg.contains("[1.01, 1000000]"),
        "{msg}"
    );
    let msg = err_of("[solver]\nmin_step = 0.0\n").to_string();
    assert!(msg.contains("solver.min_step"), "{msg}");
    let msg = err_of("[solver]\nline_search_resume = -1.0\n").to_string();
    assert!(msg.contains("solver.line_search_resume"), "{msg}");
    let msg = err_of("[solver]\nfollow_bounds = 1\n").to_string();
    assert!(msg.contains("follow_bounds"), "{msg}");
}

#[test]
fn interior_point_keys_reach_the_polish_and_bad_ones_are_refused_naming_the_key() {
    let c = Config::from_toml_str(
        "[solver]\ninterior_point_mu0 = 0.5\ninterior_point_tolerance = 1e-6\n\
         interior_point_interior = 0.01\n",
        "ip.toml",
    )
    .expect("the interior-point keys of that config are valid");
    let ip = controller::Params::from_config(&c).solver.ip;
    assert_eq!((ip.mu0, ip.tol, ip.interior), (0.5, 1e-6, 0.01));
    let d = controller::solver::IpSettings::default();
    assert_eq!(
        (ip.max_iterations, ip.feasible, ip.y_min),
        (d.max_iterations, d.feasible, d.y_min),
        "the keys set only their own fields"
    );
    let msg = err_of("[solver]\ninterior_point_interior = 0.7\n").to_string();
    assert!(
        msg.contains("solver.interior_point_interior") && msg.contains("[0.000000000001, 0.5]"),
        "{msg}"
    );
    // The barrier must start at or above the tolerance it ends at.
    let msg = err_of("[solver]\ninterior_point_tolerance = 1e-3\ninterior_point_mu0 = 1e-4\n")
        .to_string();
    assert!(msg.contains("solver.interior_point_mu0"), "{msg}");
}

#[test]
fn the_warm_polish_tolerance_reaches_the_solver_and_bad_ones_are_refused_naming_the_key() {
    let d = controller::Params::from_config(&Config::default()).solver;
    assert_eq!(d.polish_warm_tol, controller::ddp::POLISH_WARM_TOL);
    let c = Config::from_toml_str("[solver]\ninterior_point_warm_tolerance = 1e-7\n", "w.toml")
        .expect("a warm tolerance in range is valid");
    let s = controller::Params::from_config(&c).solver;
    assert_eq!(s.polish_warm_tol, 1e-7);
    assert_eq!(s.ip.tol, d.ip.tol, "the cold tolerance is its own key");
    for bad in ["0.0", "0.5", "-1e-6"] {
        let msg = err_of(&format!(
            "[solver]\ninterior_point_warm_tolerance = {bad}\n"
        ))
        .to_string();
        assert!(
            msg.contains("solver.interior_point_warm_tolerance")
                && msg.contains("[0.00000000000001, 0.01]"),
            "{bad}: {msg}"
        );
    }
    // The polish's barrier starts at or above the warm tolerance too.
    let msg = err_of("[solver]\ninterior_point_warm_tolerance = 1e-2\ninterior_point_mu0 = 1e-3\n")
        .to_string();
    assert!(msg.contains("solver.interior_point_mu0"), "{msg}");
}

#[test]
fn the_warm_polish_barrier_key_reaches_the_solver_and_a_bad_value_is_refused_naming_it() {
    let d = controller::Params::from_config(&Config::default()).solver;
    assert!(
        d.polish_warm_probing,
        "probing is the default in warm steps"
    );
    assert!(!d.ip.probing, "the cold polish keeps the levels");
    let c = Config::from_toml_str("[solver]\ninterior_point_warm_probing = false\n", "p.toml")
        .expect("a boolean is valid");
    let s = controller::Params::from_config(&c).solver;
    assert!(!s.polish_warm_probing);
    assert_eq!(s.ip, d.ip, "the key sets only its own field");
    let msg = err_of("[solver]\ninterior_point_warm_probing = 1\n").to_string();
    assert!(msg.contains("interior_point_warm_probing"), "{msg}");
}
