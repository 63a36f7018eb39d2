//! A missing or corrupt model XML names the file and says how to run set-up. Its own test binary,
//! because it changes MODERATE_DEPS_DIR for the whole process.
use envs::{make, Options};

#[test]
fn missing_and_corrupt_model_files_name_the_file_and_the_fix() {
    let dir = std::env::temp_dir().join(format!("envs-missing-deps-{}", std::process::id()));
    let assets = dir.join("gymnasium/gymnasium/envs/mujoco/assets");
    std::fs::create_dir_all(&assets).unwrap();
    std::env::set_var("MODERATE_DEPS_DIR", &dir);

    let err = make("Hopper-v4", &Options::new()).err().unwrap().to_string();
    assert!(err.contains(&assets.join("hopper.xml").display().to_string()), "{err}");
    assert!(err.contains("run scripts/setup"), "{err}");

    std::fs::write(assets.join("walker2d.xml"), "<mujoco><worldbody><body").unwrap();
    let err = make("Walker2d-v4", &Options::new()).err().unwrap().to_string();
    assert!(err.contains("walker2d.xml") && err.contains("corrupt") && err.contains("scripts/setup"), "{err}");

    // Pendulum needs no files.
    assert!(make("Pendulum-v1", &Options::new()).is_ok());
    std::env::remove_var("MODERATE_DEPS_DIR");
    assert!(make("Hopper-v4", &Options::new()).is_ok());
    std::fs::remove_dir_all(&dir).unwrap();
}
